"""Who may command formations: the commander key of a secured fleet (docs/security.md).

With `[security]` on, every process verifies formation commands against `commander.pub`, and
the operator and the leader sign the commands they issue with `commander.key` (`fleet keys`
writes both; deploy the private key only where the operator and the leader run). Without
`[security]` nothing is signed nor checked: any command that validates is taken, as before.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from fleet.config import FleetConfig
from fleet.contract.wire import FormationMsg
from fleet.runtime.zenoh_session import KeyMaterialError, key_file

if TYPE_CHECKING:  # cryptography is imported only by a secured fleet's processes: a tenth of an agent's start-up
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey

COMMANDER_KEY = "commander.key"
COMMANDER_PUB = "commander.pub"


@dataclass(frozen=True)
class Authority:
    """Checks that a formation command was issued by a holder of the commander key."""

    fleet: str
    public: Ed25519PublicKey

    def refusal(self, level: int, message: FormationMsg) -> str | None:
        """Why `message` must not count on `level`, or None when its signature verifies."""
        from fleet.contract.command_signing import verifies

        if not message.sig:
            return "unsigned (with [security] on, only the commander key's signature counts)"
        if not verifies(self.public, self.fleet, level, message):
            return f"bad commander signature (claims to be from {message.by or 'nobody'})"
        return None


@dataclass(frozen=True)
class Commander:
    """Signs the formation commands an identity issues (the operator, the leader)."""

    fleet: str
    identity: str
    key: Ed25519PrivateKey

    def sign(self, level: int, message: FormationMsg) -> FormationMsg:
        from fleet.contract.command_signing import sign

        return sign(self.key, self.fleet, level, message, self.identity)


def _load(config: FleetConfig, name: str) -> bytes:
    return Path(key_file(config.security, name)).read_bytes()


def authority_for(config: FleetConfig) -> Authority | None:
    """The fleet's command check, or None without `[security]` (every valid command counts)."""
    if not config.security.enabled:
        return None
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey

    public = serialization.load_pem_public_key(_load(config, COMMANDER_PUB))
    if not isinstance(public, Ed25519PublicKey):
        raise KeyMaterialError(f"[security] {COMMANDER_PUB} in {config.security.dir}: not an Ed25519 public key")
    return Authority(config.fleet.name, public)


def commander_for(config: FleetConfig, identity: str) -> Commander | None:
    """The signer of `identity`'s commands, or None without `[security]`; KeyMaterialError (one
    line) when the commander key is not on this machine."""
    if not config.security.enabled:
        return None
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

    key = serialization.load_pem_private_key(_load(config, COMMANDER_KEY), password=None)
    if not isinstance(key, Ed25519PrivateKey):
        raise KeyMaterialError(f"[security] {COMMANDER_KEY} in {config.security.dir}: not an Ed25519 private key")
    return Commander(config.fleet.name, identity, key)
