"""Formation commands signed by the fleet's commander key (Ed25519), so that who issued one
cannot be forged by whoever relays it.

With `[security]` on, only the operator and the leader hold `commander.key`; every process holds
`commander.pub` and accepts a formation command only if its signature verifies, whether it came
as a put, a query reply or a relayed history. Any robot may still relay signed commands (late
joiners learn the formation from whoever is alive), but none can make or alter one.

The signed bytes are fixed-width and name the fleet and the level, so a command cannot be
replayed on another level or another fleet.
"""

from __future__ import annotations

import struct

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey

from fleet.contract.wire import FormationMsg

_DOMAIN = b"fleet formation command v1\0"


def canonical_bytes(fleet: str, level: int, message: FormationMsg) -> bytes:
    """What is signed: the fleet, the level, the issuer and the six numbers of the command."""
    head = _DOMAIN + fleet.encode() + b"\0" + message.by.encode() + b"\0"
    m = message
    return head + struct.pack(">i6d", level, m.phi, m.alpha, m.beta, m.gamma, m.start, m.duration)


def sign(key: Ed25519PrivateKey, fleet: str, level: int, message: FormationMsg, by: str) -> FormationMsg:
    """`message` issued by `by` and signed with the commander key."""
    unsigned = message.model_copy(update={"by": by, "sig": ""})
    signature = key.sign(canonical_bytes(fleet, level, unsigned))
    return unsigned.model_copy(update={"sig": signature.hex()})


def verifies(key: Ed25519PublicKey, fleet: str, level: int, message: FormationMsg) -> bool:
    """Whether `message` carries a valid commander signature for this fleet and level."""
    if len(message.sig) != 128:
        return False
    try:
        key.verify(bytes.fromhex(message.sig), canonical_bytes(fleet, level, message))
    except (InvalidSignature, ValueError):
        return False
    return True
