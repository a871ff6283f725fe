#!/usr/bin/env bash
# Build the radswarm image and fly the rehearsal stack of docker/compose.yaml in containers:
# the fleet router, one sitl-sim per vehicle and gcs serve, a mission to a decision, then a clean
# stop; then the same with the signed overlay (docker/compose.signed.yaml). Where no image
# registry is reachable, the base image is made from Debian's packages (debootstrap).
#
#   sudo docker/rehearse.sh                 # podman (installed when missing), or docker if its engine runs
#   docker/rehearse.sh --only signed        # one variant
#   docker/rehearse.sh --store DIR          # podman: images in DIR (an empty DIR is a clean store)
#   docker/rehearse.sh --base python:3.11-slim   # a base from a registry instead of debootstrap
#
# Exit codes: 0 every variant decided and stopped cleanly; 1 a mission did not decide, or a
# container did not stop cleanly; 2 bad usage; 3 a prerequisite is missing and cannot be
# installed here (the message says how); 4 the base image or the radswarm image did not build.
# See docker/README.md, "Rehearse with rehearse.sh".
set -euo pipefail

DOCKER_DIR="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
REPO="$(dirname "$DOCKER_DIR")"
LOCAL_BASE="localhost/bookworm-py:local"
IMAGE="localhost/radswarm:latest"
# The rehearsal's source: four times configs/sim.toml's (about 20 uCi instead of 5, as
# tests/test_e2e_demo.py's hot demo), so the sequential test decides within seconds of the
# formation instead of the paper's 50 s window, and a hot target is not missed by chance.
PAPER_A="1.7e4"
HOT_A="6.8e4"
HOT_INTENSITY="68000.0"
MISSION_TIMEOUT_S="${RADSWARM_MISSION_TIMEOUT:-300}"

engine="${RADSWARM_ENGINE:-}"
store=""
base=""
variants=(plain signed)

say() { printf '[rehearse %4ss] %s\n' "$SECONDS" "$*"; }
die() { local code="$1"; shift; printf 'rehearse: %s\n' "$*" >&2; exit "$code"; }
usage() { sed -n '2,15p' "${BASH_SOURCE[0]}" | sed 's/^# \{0,1\}//'; }

while [ $# -gt 0 ]; do
    case "$1" in
        --only) [ $# -ge 2 ] || die 2 "--only needs plain or signed"
                case "$2" in plain|signed) variants=("$2") ;; *) die 2 "--only: plain or signed, not $2" ;; esac
                shift 2 ;;
        --store) [ $# -ge 2 ] || die 2 "--store needs a directory"; store="$2"; shift 2 ;;
        --base) [ $# -ge 2 ] || die 2 "--base needs an image"; base="$2"; shift 2 ;;
        --engine) [ $# -ge 2 ] || die 2 "--engine needs podman or docker"; engine="$2"; shift 2 ;;
        -h|--help) usage; exit 0 ;;
        *) usage >&2; die 2 "unknown argument: $1" ;;
    esac
done

is_root() { [ "$(id -u)" = 0 ]; }

apt_install() {
    if ! is_root || ! command -v apt-get >/dev/null 2>&1; then
        die 3 "$* missing: install them (Debian: sudo apt-get install -y $*) or run this as root"
    fi
    say "installing $* (apt-get)"
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "$@" >/dev/null \
        || { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "$@" >/dev/null; } \
        || die 3 "apt-get install $* failed"
}

# --- the engine -------------------------------------------------------------------------------
# docker only where its engine answers: a docker client without an engine (a common CI image)
# falls through to podman.
if [ -z "$engine" ]; then
    if command -v docker >/dev/null 2>&1 && docker info >/dev/null 2>&1; then
        engine=docker
    else
        engine=podman
    fi
fi
case "$engine" in
    podman)
        missing=()
        command -v podman >/dev/null 2>&1 || missing+=(podman)
        command -v runc >/dev/null 2>&1 || missing+=(runc)
        [ ${#missing[@]} -eq 0 ] || apt_install "${missing[@]}"
        ;;
    docker) command -v docker >/dev/null 2>&1 || die 3 "--engine docker: no docker here" ;;
    *) die 2 "--engine: podman or docker, not $engine" ;;
esac
[ -z "$store" ] || [ "$engine" = podman ] || die 2 "--store is podman's (--root); docker keeps one store"

ENGINE=("$engine")
if [ "$engine" = podman ]; then
    # crun, podman's default runtime, refuses hosts with hybrid cgroups; runc runs on both, and
    # cgroupfs needs no systemd.
    ENGINE+=(--cgroup-manager=cgroupfs --runtime runc)
    if [ -n "$store" ]; then
        mkdir -p "$store"
        store="$(cd "$store" && pwd)"
        ENGINE+=(--root "$store/root" --runroot "$store/run")
    fi
    conf=/etc/containers/containers.conf
    if [ ! -e "$conf" ]; then
        if is_root; then
            say "writing $conf (default_ulimits = [])"
            mkdir -p /etc/containers
            # Only what the containers need: the default ulimits are refused by the runtime on
            # hosts whose limits are lower than podman's built-in defaults.
            cat > "$conf" <<'EOF'
# Written by radswarm's docker/rehearse.sh because none existed: podman's built-in default
# ulimits (nofile, nproc) are refused on hosts whose own limits are lower.
[containers]
default_ulimits = []
EOF
        else
            say "no $conf: if containers fail to start on ulimits, add [containers] default_ulimits = []"
        fi
    elif ! grep -q '^[[:space:]]*default_ulimits[[:space:]]*=' "$conf"; then
        say "$conf exists and sets no default_ulimits: left as it is; if containers fail on" \
            "RLIMIT_NOFILE, add default_ulimits = [] under [containers]"
    fi
fi
say "engine: ${ENGINE[*]}"

have_image() { "${ENGINE[@]}" image inspect "$1" >/dev/null 2>&1; }

# --- the base image ---------------------------------------------------------------------------
t_base=0
if [ -n "$base" ]; then
    say "base: $base (given)"
elif have_image "$LOCAL_BASE"; then
    base="$LOCAL_BASE"
    say "base: $base (in the store)"
else
    base="$LOCAL_BASE"
    command -v debootstrap >/dev/null 2>&1 || apt_install debootstrap
    is_root || die 3 "debootstrap needs root: run this as root, or give --base IMAGE"
    # deb.debian.org first; else the machine's own Debian mirror, as apt knows it.
    mirrors=(http://deb.debian.org/debian)
    while read -r uri; do mirrors+=("$uri"); done < <(
        { grep -hsE '^URIs:' /etc/apt/sources.list.d/*.sources | awk '{print $2}'
          grep -hsE '^deb ' /etc/apt/sources.list /etc/apt/sources.list.d/*.list | awk '{print $2}'; } \
        | grep -v -- '-security' | grep -v '^$' || true)
    mirror=""
    for m in "${mirrors[@]}"; do
        if command -v curl >/dev/null 2>&1; then
            curl -fsS -m 10 -o /dev/null "$m/dists/bookworm/Release" 2>/dev/null && { mirror="$m"; break; }
        elif command -v wget >/dev/null 2>&1; then
            wget -q -T 10 -O /dev/null "$m/dists/bookworm/Release" && { mirror="$m"; break; }
        else
            mirror="$m"; break    # nothing to probe with: debootstrap says whether it answers
        fi
    done
    [ -n "$mirror" ] || die 4 "no Debian mirror answers (tried: ${mirrors[*]}); give --base IMAGE"
    say "base: debootstrap bookworm minbase + python3 + python3-venv from $mirror"
    t0=$SECONDS
    rootfs="$(mktemp -d -t radswarm-base.XXXXXX)"
    trap 'rm -rf "$rootfs"' EXIT
    debootstrap --variant=minbase --include=python3,python3-venv bookworm "$rootfs" "$mirror" \
        > "$rootfs.log" 2>&1 || { tail -20 "$rootfs.log" >&2; die 4 "debootstrap failed (log above)"; }
    rm -f "$rootfs.log"
    # The package cache is no part of the image; the package lists stay out too (apt-get update
    # fetches them where a build step installs anything).
    rm -rf "$rootfs"/var/cache/apt/archives/*.deb "$rootfs"/var/lib/apt/lists/*
    # The base trusts what this host trusts: a host that reaches PyPI through a TLS-inspecting
    # proxy has the proxy's CA among its local certificates, and the build's pip must too. pip
    # carries its own CA list, hence PIP_CERT (the system bundle, the local CAs included).
    if compgen -G "/usr/local/share/ca-certificates/*.crt" >/dev/null; then
        cp /usr/local/share/ca-certificates/*.crt "$rootfs/usr/local/share/ca-certificates/"
        chroot "$rootfs" update-ca-certificates >/dev/null 2>&1 \
            || die 4 "update-ca-certificates in the base failed"
        cas=(/usr/local/share/ca-certificates/*.crt)
        say "base: trusts this host's local CAs (${#cas[@]})"
    fi
    quiet=(); [ "$engine" != podman ] || quiet=(--quiet)
    tar -C "$rootfs" -c . | "${ENGINE[@]}" import "${quiet[@]}" \
        --change 'ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
        --change 'ENV PIP_CERT=/etc/ssl/certs/ca-certificates.crt' \
        --change 'CMD ["python3"]' - "$LOCAL_BASE" >/dev/null || die 4 "importing the base failed"
    rm -rf "$rootfs"
    trap - EXIT
    t_base=$((SECONDS - t0))
    say "base: $LOCAL_BASE made in ${t_base} s"
fi

# --- the radswarm image -----------------------------------------------------------------------
build=(build -f "$DOCKER_DIR/radswarm/Dockerfile" -t "$IMAGE" --build-arg "BASE=$base")
# Every dependency has an amd64 wheel: the compilers are needed only where one does not.
[ "$(uname -m)" != x86_64 ] || build+=(--build-arg BUILD_PACKAGES=)
# BuildKit finds Dockerfile.dockerignore beside the Dockerfile; podman is told.
[ "$engine" != podman ] || build+=(--ignorefile "$DOCKER_DIR/radswarm/Dockerfile.dockerignore")
say "image: building $IMAGE from $base"
t0=$SECONDS
build_log="$(mktemp -t radswarm-build.XXXXXX)"
if ! nice -n 10 "${ENGINE[@]}" "${build[@]}" "$REPO" > "$build_log" 2>&1; then
    tail -40 "$build_log" >&2
    rm -f "$build_log"
    die 4 "the image did not build (the end of its log above)"
fi
rm -f "$build_log"
t_image=$((SECONDS - t0))
say "image: built in ${t_image} s"

# --- the stack --------------------------------------------------------------------------------
prefix=""
files=""
containers=()

cleanup() {
    [ -n "$prefix" ] || return 0
    local c
    for c in "${containers[@]}"; do "${ENGINE[@]}" rm -f "$c" >/dev/null 2>&1 || true; done
    "${ENGINE[@]}" network rm "$prefix" >/dev/null 2>&1 || true
    for v in fleet-ca fleet-certs gcs-data; do "${ENGINE[@]}" volume rm -f "$prefix-$v" >/dev/null 2>&1 || true; done
    [ -z "$files" ] || rm -rf "$files"
    prefix=""
    files=""
    containers=()
}
trap cleanup EXIT
trap 'cleanup; exit 130' INT TERM

logs_of_all() {
    local c
    for c in "${containers[@]}"; do
        printf -- '--- %s (last 25 lines)\n' "$c" >&2
        "${ENGINE[@]}" logs --tail 25 "$c" >&2 2>&1 || true
    done
}

state() { "${ENGINE[@]}" inspect --format '{{.State.Status}}' "$1" 2>/dev/null || echo gone; }

declare -A run_s decision
fly() {
    local variant="$1" t0=$SECONDS compose=("/compose/compose.yaml") name kind args argv=() out c
    local services=()    # the long-running services but gcs, in start order
    prefix="radswarm-rehearse-$variant"
    # Leftovers of an interrupted run of the same variant.
    for c in $("${ENGINE[@]}" ps -aq --filter "name=^$prefix-"); do
        "${ENGINE[@]}" rm -f "$c" >/dev/null 2>&1 || true
    done
    "${ENGINE[@]}" network rm "$prefix" >/dev/null 2>&1 || true
    for v in fleet-ca fleet-certs gcs-data; do "${ENGINE[@]}" volume rm -f "$prefix-$v" >/dev/null 2>&1 || true; done

    files="$(mktemp -d -t radswarm-rehearse.XXXXXX)"
    chmod 755 "$files"
    local toml
    for toml in compose-sim.toml compose-sim-signed.toml; do
        sed "s/^a = $PAPER_A\$/a = $HOT_A/" "$DOCKER_DIR/$toml" > "$files/$toml"
        grep -q "^a = $HOT_A\$" "$files/$toml" || die 1 "$toml has no 'a = $PAPER_A' line to strengthen"
    done
    local file_args=(--local-file compose-sim.toml --local-file compose-sim-signed.toml)
    if [ "$variant" = signed ]; then
        compose+=("/compose/compose.signed.yaml")
        mkdir -m 755 "$files/keys"
        # A fresh fleet key for this run only, never in the repository; readable by uid 10001.
        od -An -tx1 -N32 /dev/urandom | tr -d ' \n' > "$files/keys/fleet.key"
        echo >> "$files/keys/fleet.key"
        chmod 644 "$files/keys/fleet.key"
        file_args+=(--local-file keys/fleet.key)
    fi

    "${ENGINE[@]}" network create "$prefix" >/dev/null
    local plan
    plan="$("${ENGINE[@]}" run --rm --network none -v "$DOCKER_DIR:/compose:ro" "$IMAGE" \
        python /compose/rehearse_plan.py "${compose[@]}" --prefix "$prefix" --bind-dir "$DOCKER_DIR" \
        --files-dir "$files" "${file_args[@]}" --env "TARGET_EPOCH=$(date +%s)" \
        --source-intensity "$HOT_INTENSITY" --image "$IMAGE")" || die 1 "$variant: reading the compose files failed"

    while IFS=$'\t' read -r name kind args; do
        eval "argv=($args)"
        containers+=("$prefix-$name")
        if [ "$kind" = once ]; then
            say "$variant: $name (once)"
            "${ENGINE[@]}" run "${argv[@]}" >/dev/null 2>&1 || { logs_of_all; die 1 "$variant: $name failed"; }
        else
            say "$variant: $name"
            # Its output is the container id, and on the network's first container a note of
            # aardvark-dns (no syslog in a container host like CI's): shown only if it fails.
            out="$("${ENGINE[@]}" run -d "${argv[@]}" 2>&1)" \
                || { printf '%s\n' "$out" >&2; logs_of_all; die 1 "$variant: $name did not start"; }
            [ "$name" = gcs ] || services+=("$prefix-$name")
        fi
    done <<< "$plan"

    # With on_decision = "land", gcs serve lands the team and exits once decided.
    say "$variant: flying (gcs serve exits once decided and landed; at most $MISSION_TIMEOUT_S s)"
    # Polled rather than waited on: a service that dies before the decision (a router that
    # refuses its configuration, say) is a failure now, not at the time limit.
    local rc deadline=$((SECONDS + MISSION_TIMEOUT_S))
    while [ "$(state "$prefix-gcs")" = running ]; do
        for c in "${services[@]}"; do
            [ "$(state "$c")" = running ] || { logs_of_all; die 1 "$variant: $c exited before the decision"; }
        done
        [ "$SECONDS" -lt "$deadline" ] || { logs_of_all; die 1 "$variant: no decision within $MISSION_TIMEOUT_S s"; }
        sleep 2
    done
    rc="$("${ENGINE[@]}" inspect --format '{{.State.ExitCode}}' "$prefix-gcs")"
    local said
    said="$("${ENGINE[@]}" logs "$prefix-gcs" 2>&1 | grep -o 'DECISION: .*' | tail -1 || true)"
    if [ "$rc" != 0 ] || [ -z "$said" ]; then
        logs_of_all
        die 1 "$variant: gcs serve exited with $rc${said:+ ($said)}${said:- and no DECISION line}"
    fi
    say "$variant: $said"
    # The rehearsal's source is hot: anything else is a missed detection, which a starved host
    # can cause (count batches refused as from the future when the vehicles' clocks jump).
    # Reported, not failed: the run is a rehearsal of the stack, not of the detector.
    case "$said" in
        "DECISION: radioactive "*) ;;
        *) say "$variant: note: the simulated source is hot; the ground station's last words on refused count batches:"
           "${ENGINE[@]}" logs "$prefix-gcs" 2>&1 | grep 'refused' | tail -3 | sed 's/^/    /' || true ;;
    esac
    # In reverse start order, as compose stops a stack: the vehicles, then the router. SIGINT
    # (the services' stop_signal) is the clean stop of both console scripts.
    local bad=() k
    for ((k = ${#services[@]} - 1; k >= 0; k--)); do
        c="${services[k]}"
        "${ENGINE[@]}" stop "$c" >/dev/null
        rc="$("${ENGINE[@]}" inspect --format '{{.State.ExitCode}}' "$c")"
        [ "$rc" = 0 ] || bad+=("$c=$rc")
    done
    if [ ${#bad[@]} -gt 0 ]; then
        logs_of_all
        die 1 "$variant: not a clean stop (exit codes ${bad[*]})"
    fi
    run_s[$variant]=$((SECONDS - t0))
    decision[$variant]="$said"
    say "$variant: stopped cleanly, ${run_s[$variant]} s"
    cleanup
}

for variant in "${variants[@]}"; do
    fly "$variant"
done

echo
echo "rehearsal: engine $engine, base $base"
printf '  base image      %4s s%s\n' "$t_base" "$([ "$t_base" = 0 ] && echo ' (reused)')"
printf '  radswarm image  %4s s\n' "$t_image"
for variant in "${variants[@]}"; do
    printf '  %-14s  %4s s  %s\n' "$variant mission" "${run_s[$variant]}" "${decision[$variant]}"
done
printf '  total           %4s s\n' "$SECONDS"
