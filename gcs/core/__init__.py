"""The ground station's pure algorithms: no sockets, no clocks, no processes.

Detection and its Chernoff bounds (``detection``), the fusing likelihood-ratio test
(``fusion``), the formation QP (``formation``) and its nonlinear reference optimum
(``reference``), vehicle-to-goal assignment (``assignment``), the navigation function
(``navigation``), the safety filter (``safety``), the per-vehicle reference generator
(``planner``), the loop body (``station``), the typed parameters (``params``) and pre-flight
planning (``plan``).
"""
