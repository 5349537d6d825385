"""Ed25519 signatures on model cards: the robot runs only models signed by a key it trusts.

A card (`x.json` beside `x.onnx`) carries the model's SHA-256; its `signature` field signs the
rest of the card, serialised canonically (sorted keys, no spaces, UTF-8), so neither the model
nor anything the card says about it can change without breaking the signature.

Keys are written as text: a public key is ``ed25519:<base64 of the 32 raw bytes>``; a private
key file holds ``ed25519-private:<base64 of the 32-byte seed>`` and must not be readable by
group or others (mode 0600). `harvest keys init` makes one, `harvest sign MODEL` signs a card.
"""

from __future__ import annotations

import base64
import binascii
import hashlib
import json
import os
import stat
from pathlib import Path

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey

PUBLIC_PREFIX = "ed25519:"
PRIVATE_PREFIX = "ed25519-private:"
#: the development key the shipped models are signed with (its private half is not in the
#: repository); a site replaces it in its config with its own key and re-signs what it trusts
DEVELOPMENT_KEY = "ed25519:eRaUCgs2SGKJQ8Y1Rfg0orBUAY+VyNKa8q5GW/e4XOc="


def signing_key_path() -> Path:
    """Where this user's private signing key lives: $HARVEST_SIGNING_KEY, else
    ~/.config/tomato-harvester/signing.key (never inside the repository)."""
    return Path(os.environ.get("HARVEST_SIGNING_KEY") or "~/.config/tomato-harvester/signing.key").expanduser()


def developer_trust() -> tuple[str, ...]:
    """The keys the development tools (eval, demo, bench, export) trust: the development key and
    the public half of this user's own signing key, if there is one. The robot service trusts
    only its config's `models.trusted_keys`."""
    keys = [DEVELOPMENT_KEY]
    try:
        keys.append(public_key_text(load_private_key(signing_key_path())))
    except SignatureError:
        pass
    return tuple(dict.fromkeys(keys))


class SignatureError(ValueError):
    """A card that is unsigned, signed by an untrusted key, or whose signature does not verify."""


def _b64(data: bytes) -> str:
    return base64.b64encode(data).decode("ascii")


def _unb64(text: str, n: int, what: str) -> bytes:
    try:
        raw = base64.b64decode(text.encode("ascii"), validate=True)
    except (binascii.Error, UnicodeEncodeError, ValueError):
        raise SignatureError(f"{what} is not base64") from None
    if len(raw) != n:
        raise SignatureError(f"{what} must hold {n} bytes, got {len(raw)}")
    return raw


def parse_public_key(text: str) -> Ed25519PublicKey:
    """A public key from its text form (SignatureError if malformed)."""
    if not isinstance(text, str) or not text.startswith(PUBLIC_PREFIX):
        raise SignatureError(f"a public key must look like {PUBLIC_PREFIX}<base64>, got {str(text)[:40]!r}")
    return Ed25519PublicKey.from_public_bytes(_unb64(text[len(PUBLIC_PREFIX):], 32, "public key"))


def public_key_text(key: Ed25519PrivateKey | Ed25519PublicKey) -> str:
    pub = key.public_key() if isinstance(key, Ed25519PrivateKey) else key
    raw = pub.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)
    return PUBLIC_PREFIX + _b64(raw)


def key_id(public_text: str) -> str:
    """A short name of a public key: the first 16 hex digits of the SHA-256 of its raw bytes."""
    raw = _unb64(public_text[len(PUBLIC_PREFIX):], 32, "public key")
    return hashlib.sha256(raw).hexdigest()[:16]


def canonical(card: dict) -> bytes:
    """The bytes a signature covers: the card without its `signature`, canonically serialised."""
    body = {k: v for k, v in card.items() if k != "signature"}
    return json.dumps(body, sort_keys=True, separators=(",", ":"), ensure_ascii=False, allow_nan=False).encode()


def new_key(path: Path) -> str:
    """Write a new private key to `path` (mode 0600, never overwriting); return its public key."""
    path = Path(path)
    if path.exists():
        raise FileExistsError(f"{path} exists; refusing to overwrite a key")
    path.parent.mkdir(parents=True, exist_ok=True)
    key = Ed25519PrivateKey.generate()
    seed = key.private_bytes(serialization.Encoding.Raw, serialization.PrivateFormat.Raw,
                             serialization.NoEncryption())
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(PRIVATE_PREFIX + _b64(seed) + "\n")
    return public_key_text(key)


def load_private_key(path: Path) -> Ed25519PrivateKey:
    """The private key in `path`; refused when group or others may read it."""
    path = Path(path)
    if not path.is_file():
        raise SignatureError(f"no private key at {path}")
    mode = stat.S_IMODE(path.stat().st_mode)
    if mode & 0o077:
        raise SignatureError(f"{path} is readable by others (mode {mode:o}); chmod 600 it")
    text = path.read_text().strip()
    if not text.startswith(PRIVATE_PREFIX):
        raise SignatureError(f"{path} is not a private key of this project")
    return Ed25519PrivateKey.from_private_bytes(_unb64(text[len(PRIVATE_PREFIX):], 32, "private key"))


def sign_card(card: dict, key: Ed25519PrivateKey) -> dict:
    """The card with a `signature` over everything else in it."""
    pub = public_key_text(key)
    return {**{k: v for k, v in card.items() if k != "signature"},
            "signature": {"key": pub, "key_id": key_id(pub), "ed25519": _b64(key.sign(canonical(card)))}}


def write_signed_card(path: Path, card: dict, key: Ed25519PrivateKey | None = None) -> dict:
    """Sign `card` with `key` (default: this user's signing key) and write it to `path` atomically;
    return the signed card. SignatureError when there is no key to sign with."""
    if key is None:
        where = signing_key_path()
        if not where.exists():
            raise SignatureError(f"no signing key at {where}: make one with `harvest keys init` "
                                 "(or set HARVEST_SIGNING_KEY)")
        key = load_private_key(where)
    signed = sign_card(card, key)
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(signed, indent=2) + "\n")
    os.replace(tmp, path)
    return signed


def verify_signature(card: dict, trusted: list[str] | tuple[str, ...]) -> str:
    """The public key (text) of a trusted signer whose signature on `card` verifies; SignatureError
    otherwise (unsigned, unknown signer, bad signature)."""
    sig = card.get("signature")
    if not isinstance(sig, dict) or not isinstance(sig.get("ed25519"), str):
        raise SignatureError("the card is not signed")
    signer = sig.get("key")
    if signer not in set(trusted):
        raise SignatureError(f"the card is signed by {str(signer)[:24]}…, which is not a trusted key")
    try:
        body = canonical(card)
    except ValueError:
        raise SignatureError("the card holds values JSON cannot carry (NaN or infinity)") from None
    try:
        parse_public_key(signer).verify(_unb64(sig["ed25519"], 64, "signature"), body)
    except InvalidSignature:
        raise SignatureError("the card's signature does not verify: the card or the model was changed") from None
    return signer
