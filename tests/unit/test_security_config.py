"""[security] and [zenoh.sites] validation, the zenoh configuration per identity, and fleet keys."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from cryptography import x509
from cryptography.x509.oid import NameOID

from fleet.config import ConfigError, parse_config
from fleet.contract.keys import Keys
from fleet.core.hierarchy import LEADER
from fleet.ops.credentials import generate
from fleet.runtime.authority import authority_for, commander_for
from fleet.runtime.zenoh_session import (
    KeyMaterialError,
    build_config,
    fleet_identities,
    hosted_identities,
    identity_for_robots,
)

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
    assert len(written.files) == 2 + 3 * 12 + 4 and sorted(p.name for p in written.files) == sorted(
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
        "fleet/x/cell/*/*/2/1/3",  # its pose copies under any spatial cell (the safety layer's neighbours)
        "fleet/x/reference/2/1/3",
        "fleet/x/status/2/1/3",
        "fleet/x/batch/2/1/3",  # its process's batch for watchers
    ]
    assert (
        "command" in granted["operator"]
        and "command" in granted["robot-0-0-0"]
        and "command" not in granted["robot-2-1-3"]
    )
    # `fleet obstacle` publishes as the operator; a robot may not place obstacles for the others.
    assert rules["obstacle"]["key_exprs"] == ["fleet/x/obstacle/*"] and rules["obstacle"]["messages"] == ["put"]
    assert "obstacle" in granted["operator"] and "obstacle" not in granted["robot-2-1-3"]
    assert rules["teleop"]["key_exprs"] == ["fleet/x/teleop/**"] and "teleop" in granted["operator"]
    assert "teleop" not in granted["robot-2-1-3"]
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


def test_hosts_get_identities_speaking_for_exactly_their_robots(tmp_path: Path) -> None:
    config = parse_config(SECURED.replace("[fleet]\n", "[fleet]\nrobots_per_process = 4\n"), base_dir=tmp_path)
    labels = config.robot_labels()
    hosts = hosted_identities(config)
    assert hosts == {"host-0-0-0": labels[:4], "host-2-1-2": labels[4:8]}  # the last group is one robot
    assert identity_for_robots(config, labels[:4]) == "host-0-0-0"
    assert identity_for_robots(config, labels[8:]) == "robot-2-2-3"
    assert identity_for_robots(config, labels[1:3]) == "robot-1-0-1"  # not a group: its first robot, as before
    written = generate(config, tmp_path / "keys")
    assert {"host-0-0-0", "host-2-1-2"} <= set(written.identities) == set(fleet_identities(config))
    router = build_config(
        config.zenoh, mode="router", keys=Keys("x"), acl_identities=fleet_identities(config), acl_hosts=hosts
    )
    acl = json.loads(router.get_json("access_control"))
    rules = {rule["id"]: rule for rule in acl["rules"]}
    granted = {policy["subjects"][0]: set(policy["rules"]) for policy in acl["policies"]}
    own = rules["own-host-2-1-2"]["key_exprs"]
    assert len(own) == 17 and "fleet/x/pose/2/2/1" in own and "fleet/x/pose/2/2/3" not in own
    assert "fleet/x/batch/2/1/2" in own and "fleet/x/batch/2/2/1" not in own  # one batch, named for its first
    assert "fleet/x/cell/*/*/2/2/1" in own and "fleet/x/cell/*/*/2/2/3" not in own
    assert rules["alive-host-0-0-0"]["key_exprs"] == [f"fleet/x/alive/{label}" for label in labels[:4]]
    assert LEADER in labels[:4] and "command" in granted["host-0-0-0"] and "command" not in granted["host-2-1-2"]


def test_commander_key_signs_and_every_identity_verifies(tmp_path: Path) -> None:
    from fleet.contract.wire import FormationMsg

    config = parse_config(SECURED, base_dir=tmp_path)
    assert authority_for(parse_config(BASE)) is None and commander_for(parse_config(BASE), "operator") is None
    with pytest.raises(KeyMaterialError, match=r"commander\.pub in .*: missing"):
        authority_for(config)
    generate(config, tmp_path / "keys")
    assert (tmp_path / "keys" / "commander.key").stat().st_mode & 0o777 == 0o600
    authority, commander = authority_for(config), commander_for(config, "operator")
    assert authority is not None and commander is not None
    message = FormationMsg(phi=0.0, alpha=1.0, beta=4.0, gamma=0.0, start=1.0e9, duration=1.0)
    signed = commander.sign(1, message)
    assert signed.by == "operator" and authority.refusal(1, signed) is None
    assert "unsigned" in (authority.refusal(1, message) or "")
    assert "bad commander signature" in (authority.refusal(2, signed) or "")  # not valid on another level
    forged = signed.model_copy(update={"beta": 4.5})
    assert "bad commander signature" in (authority.refusal(1, forged) or "")
    other = tmp_path / "other"
    generate(config, other)  # another fleet's commander key does not verify here
    config_other = parse_config(SECURED.replace('dir = "keys"', 'dir = "other"'), base_dir=tmp_path)
    stranger = commander_for(config_other, "operator")
    assert stranger is not None and authority.refusal(1, stranger.sign(1, message)) is not None
