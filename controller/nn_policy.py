"""Neural balance policy runtime: the bias-free 12-10-10-6 tanh network, numpy only.

This module is imported by the 500 Hz controller process and must never import torch.

Normalisation (decided once, shared with ``trainer/`` and the certificate):

* The network acts on the **scaled error** ``x = e / e_scale`` with ``e_scale`` the Table I box
  ``SAFETY_BOX`` (so the safety box is ``|x_i| <= 1``).
* Its raw output ``y = W3 tanh(W2 tanh(W1 x))`` is dimensionless; the force increment is
  ``δu = du_scale * y`` [N]. The trainer sets ``du_scale`` to the per-component RMS of the
  teacher's δu over the training set (floored at 1 N), so the regression targets are O(1).

The certificate is for exactly this map: in the scaled coordinates the plant is
``x⁺ = S⁻¹ A_d S x + S⁻¹ B_d D y`` with ``S = diag(e_scale)``, ``D = diag(du_scale)``
(see ``trainer/certificate.py``).

File format (``save_model``/``load_model``): one ``.npz`` holding float64 arrays ``W1``, ``W2``,
``W3``, ``e_scale``, ``du_scale`` and a unicode scalar ``info_json`` with
``{"format", "version", "pair", "certificate", "meta"}``. Loading needs no pickle.
"""

from __future__ import annotations

import json
import math
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from go2.constants import N_DU, N_E, PAIRS, SAFETY_BOX

N_HIDDEN = 10
FORMAT_NAME = "ultraslow-tanh-policy"
FORMAT_VERSION = 1

#: Array name -> expected shape of a shipped 12-10-10-6 model file.
MODEL_SHAPES: dict[str, tuple[int, ...]] = {
    "W1": (N_HIDDEN, N_E),
    "W2": (N_HIDDEN, N_HIDDEN),
    "W3": (N_DU, N_HIDDEN),
    "e_scale": (N_E,),
    "du_scale": (N_DU,),
}


class ModelError(Exception):
    """A policy or model file is malformed (one-line message: array, shape, what is expected)."""


def _as_matrix(name: str, a: Any, shape: tuple[int, ...] | None = None) -> np.ndarray:
    arr = np.asarray(a)
    if arr.dtype.kind not in "fiu":
        raise ModelError(f"{name}: dtype {arr.dtype} is not a real number type (expected float64)")
    arr = np.ascontiguousarray(arr, dtype=np.float64)
    if shape is not None and arr.shape != shape:
        raise ModelError(f"{name}: shape {arr.shape}, expected {shape}")
    if not np.all(np.isfinite(arr)):
        raise ModelError(f"{name}: shape {arr.shape} holds NaN or inf; all values must be finite")
    return arr


class TanhPolicy:
    """δu = du_scale ⊙ W3 tanh(W2 tanh(W1 (e / e_scale))), no biases.

    W1: (n1, n_x), W2: (n2, n1), W3: (n_u, n2) network weights in scaled coordinates.
    e_scale: (n_x,) state scale (default the Table I box when n_x = 12) [units of e].
    du_scale: (n_u,) output scale [N] (default ones).

    The shipped networks are 12-10-10-6; other sizes are accepted for tests and toy problems.
    ``__call__`` uses preallocated hidden buffers with the scalings folded into the first and
    last layers; it returns a fresh (n_u,) array each call (safe to keep).
    """

    __slots__ = ("W1", "W2", "W3", "e_scale", "du_scale", "_W1s", "_W3s", "_h1", "_h2")

    def __init__(
        self,
        W1: np.ndarray,
        W2: np.ndarray,
        W3: np.ndarray,
        e_scale: np.ndarray | None = None,
        du_scale: np.ndarray | None = None,
    ) -> None:
        W1 = _as_matrix("W1", W1)
        W2 = _as_matrix("W2", W2)
        W3 = _as_matrix("W3", W3)
        for name, w, want in (("W1", W1, "(n1, n_x)"), ("W2", W2, "(n2, n1)"), ("W3", W3, "(n_u, n2)")):
            if w.ndim != 2 or 0 in w.shape:
                raise ModelError(f"{name}: shape {w.shape}, expected a non-empty matrix {want}")
        n1, n_x = W1.shape
        n2 = W2.shape[0]
        n_u = W3.shape[0]
        if W2.shape[1] != n1:
            raise ModelError(f"W2: shape {W2.shape}, expected ({n2}, {n1}) to follow W1 {W1.shape}")
        if W3.shape[1] != n2:
            raise ModelError(f"W3: shape {W3.shape}, expected ({n_u}, {n2}) to follow W2 {W2.shape}")
        if e_scale is None:
            e_scale = SAFETY_BOX if n_x == N_E else np.ones(n_x)
        e_scale = _as_matrix("e_scale", e_scale, (n_x,))
        du_scale = _as_matrix("du_scale", np.ones(n_u) if du_scale is None else du_scale, (n_u,))
        if np.any(e_scale <= 0.0):
            raise ModelError(f"e_scale: values {e_scale.tolist()} must all be > 0")
        if np.any(du_scale <= 0.0):
            raise ModelError(f"du_scale: values {du_scale.tolist()} must all be > 0")
        self.W1, self.W2, self.W3 = W1, W2, W3
        self.e_scale, self.du_scale = e_scale, du_scale
        self._W1s = np.ascontiguousarray(W1 / e_scale[None, :])
        self._W3s = np.ascontiguousarray(du_scale[:, None] * W3)
        self._h1 = np.empty(n1)
        self._h2 = np.empty(n2)

    @property
    def n_x(self) -> int:
        return self.W1.shape[1]

    @property
    def n_u(self) -> int:
        return self.W3.shape[0]

    @property
    def weights(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(W1, W2, W3) in scaled coordinates."""
        return self.W1, self.W2, self.W3

    def __call__(self, e: np.ndarray) -> np.ndarray:
        """δu [N], shape (n_u,), for one error state e, shape (n_x,) (physical units)."""
        h1, h2 = self._h1, self._h2
        np.dot(self._W1s, e, out=h1)
        np.tanh(h1, out=h1)
        np.dot(self.W2, h1, out=h2)
        np.tanh(h2, out=h2)
        return self._W3s @ h2

    def forward_scaled(self, x: np.ndarray) -> np.ndarray:
        """Raw network output y (dimensionless) for scaled inputs x, shape (n_x,) or (N, n_x)."""
        x = np.asarray(x, dtype=np.float64)
        return np.tanh(np.tanh(x @ self.W1.T) @ self.W2.T) @ self.W3.T

    def batch(self, e: np.ndarray) -> np.ndarray:
        """δu [N] for a batch of errors e, shape (N, n_x) -> (N, n_u)."""
        return self.forward_scaled(np.asarray(e, dtype=np.float64) / self.e_scale) * self.du_scale


def _json_default(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"certificate/meta: {type(o).__name__} is not JSON serialisable")


def _clean_json(o: Any) -> Any:
    """Replace non-finite floats with None (strict JSON has no NaN/inf)."""
    if isinstance(o, float) and not math.isfinite(o):
        return None
    if isinstance(o, dict):
        return {k: _clean_json(v) for k, v in o.items()}
    if isinstance(o, list | tuple):
        return [_clean_json(v) for v in o]
    return o


def save_model(path: str | Path, policy: TanhPolicy, certificate: dict, meta: dict) -> Path:
    """Write weights, scalings and a JSON string (certificate, pair, meta) to one ``.npz``.

    meta may hold ``"pair"`` (``lfrh`` or ``rflh``); it is also stored at the top level.
    Returns the path written (``.npz`` appended by numpy if missing).
    """
    pair = meta.get("pair")
    if pair is not None and pair not in PAIRS:
        raise ModelError(f"meta.pair: {pair!r} is not one of {', '.join(PAIRS)}")
    info = {
        "format": FORMAT_NAME,
        "version": FORMAT_VERSION,
        "pair": pair,
        "certificate": certificate,
        "meta": meta,
    }
    text = json.dumps(_clean_json(json.loads(json.dumps(info, default=_json_default))), allow_nan=False)
    path = Path(path)
    if path.suffix != ".npz":
        path = path.with_name(path.name + ".npz")
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(
        path,
        W1=policy.W1,
        W2=policy.W2,
        W3=policy.W3,
        e_scale=policy.e_scale,
        du_scale=policy.du_scale,
        info_json=np.array(text),
    )
    return path


def _read_arrays(
    npz: Any, path: Path, shapes: dict[str, tuple[int, ...]]
) -> tuple[dict[str, np.ndarray], np.ndarray]:
    with npz:
        names = set(npz.files)
        arrays: dict[str, np.ndarray] = {}
        for name, shape in shapes.items():
            if name not in names:
                raise ModelError(f"{path}: array {name} missing, expected shape {shape}")
            a = npz[name]
            if a.dtype != np.float64:
                raise ModelError(f"{path}: array {name} has dtype {a.dtype}, expected float64 {shape}")
            if a.shape != shape:
                raise ModelError(f"{path}: array {name} has shape {a.shape}, expected {shape}")
            if not np.all(np.isfinite(a)):
                raise ModelError(f"{path}: array {name} {a.shape} holds NaN or inf, expected finite values")
            arrays[name] = a
        if "info_json" not in names:
            raise ModelError(f"{path}: array info_json missing, expected a unicode scalar with the JSON info")
        raw = npz["info_json"]
    return arrays, raw


def load_model(
    path: str | Path, shapes: dict[str, tuple[int, ...]] | None = None
) -> tuple[TanhPolicy, dict, dict]:
    """Read a model file -> (policy, certificate dict, meta dict); meta gains ``"pair"``.

    shapes: expected array shapes (default ``MODEL_SHAPES``, the shipped 12-10-10-6 layout).
    Raises ModelError (one line naming the array, its shape and the expected shape).
    """
    shapes = MODEL_SHAPES if shapes is None else shapes
    path = Path(path)
    try:
        npz = np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise ModelError(f"{path}: no such model file") from None
    except (OSError, ValueError, EOFError, NotImplementedError, zipfile.BadZipFile) as exc:
        # NotImplementedError: zipfile's answer to a damaged "version needed to extract" field.
        why = f"{path}: not a readable .npz model file ({type(exc).__name__}: {exc})"
        raise ModelError(why.splitlines()[0]) from None
    try:
        arrays, raw = _read_arrays(npz, path, shapes)
    except ModelError:
        raise
    except (OSError, ValueError, EOFError, NotImplementedError, KeyError, zipfile.BadZipFile) as exc:
        raise ModelError(f"{path}: damaged .npz model file ({type(exc).__name__}: {exc})".splitlines()[0]) from None
    if raw.shape != () or raw.dtype.kind != "U":
        raise ModelError(
            f"{path}: array info_json has shape {raw.shape} dtype {raw.dtype}, expected a unicode scalar ()"
        )
    try:
        info = json.loads(str(raw))
    except json.JSONDecodeError as exc:
        raise ModelError(f"{path}: info_json is not valid JSON ({exc.msg} at {exc.pos})") from None
    fmt = info.get("format") if isinstance(info, dict) else None
    if fmt != FORMAT_NAME:
        raise ModelError(f"{path}: info_json.format is {fmt!r}, expected {FORMAT_NAME!r}")
    if info.get("version") != FORMAT_VERSION:
        raise ModelError(f"{path}: info_json.version is {info.get('version')!r}, expected {FORMAT_VERSION}")
    pair = info.get("pair")
    if pair is not None and pair not in PAIRS:
        raise ModelError(f"{path}: info_json.pair is {pair!r}, expected one of {', '.join(PAIRS)}")
    try:
        policy = TanhPolicy(arrays["W1"], arrays["W2"], arrays["W3"], arrays["e_scale"], arrays["du_scale"])
    except ModelError as exc:
        raise ModelError(f"{path}: {exc}") from None
    meta, cert = info.get("meta") or {}, info.get("certificate") or {}
    if not isinstance(meta, dict) or not isinstance(cert, dict):
        raise ModelError(f"{path}: info_json.meta and info_json.certificate must be JSON objects")
    meta = dict(meta)
    meta["pair"] = pair
    return policy, dict(cert), meta
