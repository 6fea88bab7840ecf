"""[security] and [zenoh.sites] validation, the zenoh configuration per identity, and fleet keys."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from cryptography import x509
from cryptography.x509.oid import NameOID

from fleet.config import ConfigError, parse_config
from fleet.contract.keys import Keys
from fleet.ops.credentials import generate
from fleet.runtime.zenoh_session import KeyMaterialError, build_config

BASE = (Path(__file__).resolve().parents[2] / "configs" / "example1.toml").read_text()
SECURED = (
    BASE
    + """
[zenoh]
router = "tls/127.0.0.1:7447"
[zenoh.sites.a]
listen = ["tls/127.0.0.1:7447", "tls/10.77.0.1:7447"]
routers = ["tls/10.77.0.2:7447"]
[security]
dir = "keys"
tls = true
usrpwd = true
acl = true
"""
)


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        ('[security]\nacl = true\ndir = "k"\n', "security: acl: access control needs tls or usrpwd"),
        ('[security]\ntls = true\ndir = "k"\n', "tls = true needs tls/ endpoints"),
        ("[security]\nusrpwd = true\n", "security: dir: name the directory"),
        ('[zenoh]\nrouters = ["nowhere"]\n', "zenoh.routers: an endpoint is PROTOCOL/HOST:PORT"),
        ("[security]\ntsl = true\n", "security.tsl: unknown key"),
    ],
)
def test_bad_security_tables_are_one_line_errors(extra: str, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        parse_config(BASE + extra)


def test_security_is_off_by_default_and_dir_is_relative_to_the_config(tmp_path: Path) -> None:
    assert parse_config(BASE).zenoh.security is None
    config = parse_config(SECURED, base_dir=tmp_path)
    assert config.zenoh.security is not None and config.zenoh.security.dir == str(tmp_path / "keys")
    site = config.zenoh.at_site("a")
    assert site.security == config.zenoh.security and site.listen_endpoints()[1] == "tls/10.77.0.1:7447"
    with pytest.raises(ConfigError, match=r"--site: no \[zenoh\.sites\.b\]"):
        config.zenoh.at_site("b")


def test_each_identity_gets_its_own_credentials_and_only_the_router_gets_rules(tmp_path: Path) -> None:
    config = parse_config(SECURED, base_dir=tmp_path)
    with pytest.raises(KeyMaterialError, match=r"ca\.pem in .*: missing"):
        build_config(config.zenoh, identity="operator")
    written = generate(config, tmp_path / "keys")
    assert len(written.files) == 2 + 3 * 12 + 2 and sorted(p.name for p in written.files) == sorted(
        p.name for p in (tmp_path / "keys").iterdir()
    )
    assert written.identities == [
        "router",
        "operator",
        "tools",
        *(f"robot-{lab.key().replace('/', '-')}" for lab in config.robot_labels()),
    ]
    robot = json.loads(build_config(config.zenoh, identity="robot-2-1-3").get_json("transport"))
    assert robot["link"]["tls"]["connect_certificate"].endswith("robot-2-1-3.pem")
    assert robot["auth"]["usrpwd"]["user"] == "robot-2-1-3"
    assert json.loads(build_config(config.zenoh).get_json("transport/auth/usrpwd/user")) == "tools"
    assert not json.loads(build_config(config.zenoh).get_json("access_control/enabled"))
    router = build_config(
        config.zenoh.at_site("a"),
        mode="router",
        keys=Keys("x"),
        acl_identities=["router", "operator", "robot-0-0-0", "robot-2-1-3"],
    )
    acl = json.loads(router.get_json("access_control"))
    assert acl["enabled"] and acl["default_permission"] == "deny"
    rules = {rule["id"]: rule for rule in acl["rules"]}
    granted = {policy["subjects"][0]: set(policy["rules"]) for policy in acl["policies"]}
    assert rules["own-robot-2-1-3"]["key_exprs"] == [
        "fleet/x/pose/2/1/3",
        "fleet/x/reference/2/1/3",
        "fleet/x/status/2/1/3",
    ]
    assert (
        "command" in granted["operator"]
        and "command" in granted["robot-0-0-0"]
        and "command" not in granted["robot-2-1-3"]
    )
    assert json.loads(router.get_json("connect/endpoints")) == ["tls/10.77.0.2:7447"]


def test_router_certificate_names_every_router_address(tmp_path: Path) -> None:
    config = parse_config(SECURED, base_dir=tmp_path)
    generate(config, tmp_path / "keys", extra_router_names=["fleet-router.local"])
    cert = x509.load_pem_x509_certificate((tmp_path / "keys" / "router.pem").read_bytes())
    names = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    addresses = {str(ip) for ip in names.get_values_for_type(x509.IPAddress)}
    assert {"127.0.0.1", "10.77.0.1", "10.77.0.2"} <= addresses
    assert "fleet-router.local" in names.get_values_for_type(x509.DNSName)
    robot = x509.load_pem_x509_certificate((tmp_path / "keys" / "robot-1-0-2.pem").read_bytes())
    assert robot.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == "robot-1-0-2"
