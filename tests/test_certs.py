"""Fleet credentials (protocol.credentials, ``gcs certs``): a CA, node certificates, checks before use."""

from __future__ import annotations

import datetime as dt
import stat
import subprocess
import sys
from pathlib import Path

import pytest

from protocol.credentials import (
    CertError,
    check_node_credentials,
    init_ca,
    issue,
    node_files,
    validate_node_name,
)

GCS = [str(Path(sys.executable).parent / "gcs")]


def test_a_node_certificate_names_the_node_and_is_trusted_by_its_ca(tmp_path: Path) -> None:
    ca = init_ca(tmp_path, fleet="alpha")
    info = issue(tmp_path, "vehicle-7", hosts=("10.1.2.3", "uav7.field"))
    assert ca.common_name == "alpha fleet CA"
    assert (info.common_name, info.issuer) == ("vehicle-7", "alpha fleet CA")
    assert check_node_credentials(node_files(tmp_path, "vehicle-7")).fingerprint == info.fingerprint
    for key in (tmp_path / "ca.key", tmp_path / "vehicle-7.key"):
        assert stat.S_IMODE(key.stat().st_mode) == 0o600


@pytest.mark.parametrize("node", ["gcs", "tracker", "router", "vehicle-1", "vehicle-255", "viewer-ops"])
def test_node_names_of_the_fleet_are_accepted(node: str) -> None:
    assert validate_node_name(node) == node


@pytest.mark.parametrize("node", ["vehicle-0", "vehicle-256", "vehicle-01", "viewer-", "admin", "gcs ",
                                  "gcs\n", "../gcs"])
def test_other_node_names_are_refused(node: str) -> None:
    with pytest.raises(CertError, match="node name"):
        validate_node_name(node)


def test_an_expired_certificate_is_refused(tmp_path: Path) -> None:
    init_ca(tmp_path)
    issue(tmp_path, "gcs", days=1, now=dt.datetime.now(dt.UTC) - dt.timedelta(days=3))
    with pytest.raises(CertError, match="not now"):
        check_node_credentials(node_files(tmp_path, "gcs"))


def test_a_certificate_of_another_ca_is_refused(tmp_path: Path) -> None:
    init_ca(tmp_path / "ours")
    init_ca(tmp_path / "theirs")
    issue(tmp_path / "theirs", "gcs")
    creds = node_files(tmp_path / "theirs", "gcs")
    with pytest.raises(CertError, match="not issued by the fleet CA"):
        check_node_credentials(type(creds)(ca=tmp_path / "ours" / "ca.pem", cert=creds.cert, key=creds.key))


def test_a_key_readable_by_others_or_not_the_certificates_is_refused(tmp_path: Path) -> None:
    init_ca(tmp_path)
    issue(tmp_path, "gcs")
    issue(tmp_path, "tracker")
    creds = node_files(tmp_path, "gcs")
    creds.key.chmod(0o644)
    with pytest.raises(CertError, match="mode 0644"):
        check_node_credentials(creds)
    creds.key.chmod(0o600)
    with pytest.raises(CertError, match="not the private key"):
        check_node_credentials(type(creds)(ca=creds.ca, cert=creds.cert, key=tmp_path / "tracker.key"))


def test_existing_files_are_kept_unless_forced(tmp_path: Path) -> None:
    init_ca(tmp_path)
    first = issue(tmp_path, "gcs")
    with pytest.raises(CertError, match="exists"):
        issue(tmp_path, "gcs")
    assert issue(tmp_path, "gcs", force=True).fingerprint != first.fingerprint


def test_issuing_without_a_ca_says_how_to_make_one(tmp_path: Path) -> None:
    with pytest.raises(CertError, match="gcs certs init"):
        issue(tmp_path, "gcs")


def test_the_command_line_makes_credentials_and_never_prints_a_key(tmp_path: Path) -> None:
    d = tmp_path / "creds"
    out = [subprocess.run([*GCS, "certs", *args], capture_output=True, text=True, timeout=60)
           for args in (["init", str(d)], ["issue", str(d), "vehicle-2"], ["issue", str(d), "vehicle-999"])]
    assert [o.returncode for o in out] == [0, 0, 2]
    assert "fingerprint" in out[1].stdout and "vehicle-2" in out[1].stdout
    assert out[2].stderr.startswith("error: node name 'vehicle-999'")
    printed = "".join(o.stdout + o.stderr for o in out)
    assert "PRIVATE KEY" not in printed
    assert (d / "vehicle-2.pem").read_text().startswith("-----BEGIN CERTIFICATE-----")
