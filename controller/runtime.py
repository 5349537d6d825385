"""ONNX Runtime sessions for the shipped models, with the checks that make them safe to run.

Every model file has a JSON card beside it (`x.onnx` → `x.json`) that carries its SHA-256, and
a fingerprint in the ONNX metadata (`harvest.fingerprint`) of what it was trained against.
A model whose checksum or fingerprint does not match is refused with `ModelError`.
Sessions use one intra-op thread without spinning (PyBullet or the loop share the cores),
full graph optimisation, preallocated inputs, and a warm-up run.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Sequence

import numpy as np
import onnxruntime as ort

from controller.observation import ObservationBuilder
from controller.signing import SignatureError, developer_trust, verify_signature

FINGERPRINT_KEY = "harvest.fingerprint"
CARD_KEY = "harvest.card"


class ModelError(RuntimeError):
    """A model file that must not run: missing, corrupt, or trained against something else."""


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def card_path(path: Path) -> Path:
    """The card beside a model file: `x.onnx` → `x.json`, a torch original `x.pt` → `x.torch.json`."""
    path = Path(path)
    return path.with_suffix(".torch.json" if path.suffix == ".pt" else ".json")


def verify_card(path: str | Path, trusted_keys: Sequence[str] | None = None) -> dict:
    """Check the model file against the SHA-256 its card carries and the card's signature against
    `trusted_keys` (None: `signing.developer_trust()`); return the card (ModelError if not)."""
    path = Path(path)
    if not path.is_file():
        raise ModelError(f"model file {path} is missing")
    cpath = card_path(path)
    if not cpath.is_file():
        raise ModelError(f"{path.name}: its card {cpath.name} is missing; refusing an unverified model")
    try:
        card = json.loads(cpath.read_text())
    except (OSError, ValueError) as exc:
        raise ModelError(f"{cpath.name}: unreadable card ({exc})") from None
    if not isinstance(card, dict):
        raise ModelError(f"{cpath.name}: a card must be a JSON object")
    digest = sha256_file(path)
    if card.get("sha256") != digest:
        raise ModelError(f"{path.name}: SHA-256 {digest[:16]}… does not match its card "
                         f"({str(card.get('sha256'))[:16]}…); the file is corrupt or not the shipped one")
    try:
        verify_signature(card, developer_trust() if trusted_keys is None else tuple(trusted_keys))
    except SignatureError as exc:
        raise ModelError(f"{path.name}: {exc}; refusing it") from None
    return card


def session_options(threads: int = 1, fixed_dims: dict[str, int] | None = None) -> ort.SessionOptions:
    """Single-stream CPU options, no spinning; `fixed_dims` pins named free dimensions of the
    graph (ONNX Runtime then plans that size as if it were static, which is faster)."""
    so = ort.SessionOptions()
    for name, value in (fixed_dims or {}).items():
        so.add_free_dimension_override_by_name(name, int(value))
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    so.add_session_config_entry("session.inter_op.allow_spinning", "0")
    so.log_severity_level = 3
    return so


def open_checked(path: str | Path, threads: int = 1,
                 trusted_keys: Sequence[str] | None = None) -> tuple[ort.InferenceSession, dict, dict]:
    """Verify the card (SHA-256 and signature), open the session, return (session, fingerprint, card)."""
    path = Path(path)
    card = verify_card(path, trusted_keys)
    try:
        sess = ort.InferenceSession(str(path), sess_options=session_options(threads), providers=["CPUExecutionProvider"])
    except Exception as exc:  # onnxruntime raises its own exception types
        raise ModelError(f"{path.name}: onnxruntime cannot load it ({str(exc).splitlines()[0]})") from None
    meta = sess.get_modelmeta().custom_metadata_map
    try:
        fingerprint = json.loads(meta[FINGERPRINT_KEY])
    except (KeyError, ValueError):
        raise ModelError(f"{path.name}: no {FINGERPRINT_KEY} in its metadata") from None
    return sess, fingerprint, card


class OnnxPolicy:
    """obs (n,) float32 → deterministic role-ordered action in [-1, 1] (12,)."""

    def __init__(self, path: str | Path, threads: int = 1, trusted_keys: Sequence[str] | None = None) -> None:
        self.path = Path(path)
        self.session, fp, self.card = open_checked(self.path, threads, trusted_keys)
        layout = fp.get("observation_layout")
        try:
            expected = ObservationBuilder(layout).fingerprint()
        except ValueError:
            raise ModelError(f"{self.path.name}: unknown observation layout {layout!r}") from None
        diffs = [k for k in expected if fp.get(k) != expected[k]]
        if diffs:
            raise ModelError(f"{self.path.name}: trained against a different {', '.join(diffs)} than this software; "
                             "refusing it (install the models shipped with this version, or retrain and export)")
        self.layout = layout
        self.fingerprint = fp
        self._in = self.session.get_inputs()[0].name
        self._out = self.session.get_outputs()[0].name
        self._buf = np.zeros((1, expected["observation_size"]), dtype=np.float32)
        for _ in range(5):  # warm-up: first runs allocate
            self.session.run([self._out], {self._in: self._buf})
        probe = np.random.default_rng(0).normal(0.0, 1.0, (8, expected["observation_size"])).astype(np.float32)
        probe[0] = 0.0
        try:
            out = self.batch(probe)
        except Exception as exc:  # onnxruntime's own types: wrong input shape, bad graph
            raise ModelError(f"{self.path.name}: the warm-up run failed ({str(exc).splitlines()[0]})") from None
        if out.shape != (8, 12) or not np.all(np.isfinite(out)) or np.abs(out).max() > 1.0 + 1e-6:
            raise ModelError(f"{self.path.name}: its warm-up output is not 12 finite actions in [-1, 1]; refusing it")

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        self._buf[0, :] = obs
        return self.session.run([self._out], {self._in: self._buf})[0][0]

    def batch(self, obs: np.ndarray) -> np.ndarray:
        return self.session.run([self._out], {self._in: np.ascontiguousarray(obs, dtype=np.float32)})[0]
