"""MCAP collect logs -> the imitation dataset of one support pair (the paper's Section III-B).

Contract (written by the controller's collect mode): a log holds, per two-leg hold segment,

* ``/dataset/model`` once: ``{"pair", "segment", "A" (144, row-major 12×12), "B" (72, row-major
  12×6), "r" (6: the two support feet relative to the CoM, world, interface leg order), "u_d" (6),
  "mass", "inertia" (9), "target_offset_m" (3)}``: the continuous-time LTI model ė = A e + B δu of
  that segment (r and u_d held constant within it);
* ``/dataset/sample`` every 2 ms tick: ``{"pair", "segment", "e" (12), "du" (6)}``, e in the
  ``go2.constants`` layout, du the teacher's δu of the two support feet [N].

``load_dataset`` keeps the samples of one pair, splits train/held-out **by segment** (neighbouring
ticks are nearly identical, so a random per-sample split would leak), normalises with the
``controller.nn_policy`` convention (x = e / SAFETY_BOX, y = δu / du_scale, du_scale from
``trainer.network.output_scale`` over the training split) and picks the nominal model: the
segment whose target offset is smallest, discretised by exact ZOH at ``CONTROL_DT``.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from go2.constants import CONTROL_DT, N_DU, N_E, PAIRS, SAFETY_BOX
from go2.mcaplog import LogError, read_messages, read_metadata
from trainer.certificate import zoh
from trainer.network import TrainError, output_scale, scale_dataset

MODEL_TOPIC = "/dataset/model"
SAMPLE_TOPIC = "/dataset/sample"
#: Minimum samples per split (pre-training keeps its own early-stopping split inside "train").
MIN_SAMPLES_PER_SPLIT = 2

#: Field -> number of floats of a /dataset/model message (scalars: 1).
MODEL_FIELDS: dict[str, int] = {
    "A": N_E * N_E,
    "B": N_E * N_DU,
    "r": N_DU,
    "u_d": N_DU,
    "mass": 1,
    "inertia": 9,
    "target_offset_m": 3,
}
SAMPLE_FIELDS: dict[str, int] = {"e": N_E, "du": N_DU}


class DatasetError(TrainError):
    """A log cannot make a dataset (one line: file, message, field, value, what is allowed)."""


@dataclass(frozen=True)
class NominalModel:
    """The nominal segment's model. A, B continuous [1/s, 1/(kg) ...]; A_d, B_d their ZOH at dt [s]."""

    file: str
    segment: int
    A: np.ndarray  # (12, 12)
    B: np.ndarray  # (12, 6)
    A_d: np.ndarray
    B_d: np.ndarray
    dt: float
    r_feet_world: np.ndarray  # (2, 3) support feet − CoM [m]
    u_d: np.ndarray  # (6,) reference forces of the two support feet [N]
    mass: float  # [kg]
    inertia: np.ndarray  # (3, 3) [kg·m²]
    target_offset_m: np.ndarray  # (3,) [m]

    def to_meta(self) -> dict[str, Any]:
        """JSON-ready dict (nested lists), as stored in a model file's metadata."""
        return {
            "file": self.file,
            "segment": self.segment,
            "A": self.A.tolist(),
            "B": self.B.tolist(),
            "A_d": self.A_d.tolist(),
            "B_d": self.B_d.tolist(),
            "dt": self.dt,
            "r_feet_world": self.r_feet_world.tolist(),
            "u_d": self.u_d.tolist(),
            "mass": self.mass,
            "inertia": self.inertia.tolist(),
            "target_offset_m": self.target_offset_m.tolist(),
        }


@dataclass(frozen=True)
class Dataset:
    """(e, δu) of one pair, split by segment; physical (e, du) and network (x, y) coordinates."""

    pair: str
    files: tuple[str, ...]
    e_train: np.ndarray  # (N, 12), physical units
    du_train: np.ndarray  # (N, 6) [N]
    e_val: np.ndarray
    du_val: np.ndarray
    x_train: np.ndarray  # e / e_scale
    y_train: np.ndarray  # δu / du_scale
    x_val: np.ndarray
    y_val: np.ndarray
    e_scale: np.ndarray  # (12,) the Table I box
    du_scale: np.ndarray  # (6,) [N], output_scale(du_train)
    split: str  # "segment" | "contiguous" (a single segment)
    segments_train: tuple[tuple[str, int], ...]
    segments_val: tuple[tuple[str, int], ...]
    nominal: NominalModel
    counts: dict[str, Any] = field(default_factory=dict)
    metadata: tuple[dict[str, str], ...] = ()


def _float_list(where: str, name: str, value: Any, n: int) -> np.ndarray:
    if n == 1:
        if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
            raise DatasetError(f"{where}: field {name} is {value!r}, expected a finite number")
        return np.array([float(value)])
    if not isinstance(value, list) or len(value) != n:
        got = f"{len(value)} values" if isinstance(value, list) else repr(type(value).__name__)
        raise DatasetError(f"{where}: field {name} has {got}, expected a list of {n} numbers")
    for i, v in enumerate(value):
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise DatasetError(f"{where}: field {name}[{i}] is {v!r} (NaN is logged as null), expected a finite number")
    return np.asarray(value, dtype=np.float64)


def _segment_id(where: str, msg: dict[str, Any]) -> int:
    seg = msg.get("segment")
    if isinstance(seg, bool) or not isinstance(seg, int):
        raise DatasetError(f"{where}: field segment is {seg!r}, expected an integer")
    return seg


def _pair_of(where: str, msg: dict[str, Any]) -> str:
    pair = msg.get("pair")
    if pair not in PAIRS:
        raise DatasetError(f"{where}: field pair is {pair!r}, expected one of {', '.join(PAIRS)}")
    return pair


def _read_log(path: Path, pair: str) -> tuple[dict[int, dict[str, np.ndarray]], dict[int, list[int]],
                                             np.ndarray, np.ndarray, dict[str, int]]:
    """One log -> (models by segment, sample row indices by segment, e rows, du rows, samples per pair)."""
    name = repr(str(path))
    models: dict[int, dict[str, np.ndarray]] = {}
    seg_rows: dict[int, list[int]] = {}
    e_rows: list[np.ndarray] = []
    du_rows: list[np.ndarray] = []
    per_pair = {p: 0 for p in PAIRS}
    n_msg = 0
    try:
        for topic, _t, msg in read_messages(path, (MODEL_TOPIC, SAMPLE_TOPIC)):
            n_msg += 1
            where = f"log {name}: {topic} message {n_msg}"
            msg_pair = _pair_of(where, msg)
            seg = _segment_id(where, msg)
            if topic == SAMPLE_TOPIC:
                per_pair[msg_pair] += 1
                if msg_pair != pair:
                    continue
                e = _float_list(where, "e", msg.get("e"), N_E)
                du = _float_list(where, "du", msg.get("du"), N_DU)
                seg_rows.setdefault(seg, []).append(len(e_rows))
                e_rows.append(e)
                du_rows.append(du)
            elif msg_pair == pair:
                model = {k: _float_list(where, k, msg.get(k), n) for k, n in MODEL_FIELDS.items()}
                if model["mass"][0] <= 0:
                    raise DatasetError(f"{where}: field mass is {model['mass'][0]}, expected > 0 [kg]")
                old = models.get(seg)
                if old is not None and any(not np.array_equal(old[k], model[k]) for k in MODEL_FIELDS):
                    raise DatasetError(f"{where}: segment {seg} has two different models, expected one per segment")
                models[seg] = model
    except LogError as exc:
        raise DatasetError(str(exc)) from None
    if not e_rows:
        found = ", ".join(f"{p} {n}" for p, n in per_pair.items() if n) or "none"
        raise DatasetError(f"log {name}: no {SAMPLE_TOPIC} messages of pair {pair!r} (samples found: {found})")
    missing = sorted(set(seg_rows) - set(models))
    if missing:
        raise DatasetError(
            f"log {name}: segment {missing[0]} of pair {pair!r} has samples but no {MODEL_TOPIC} message"
        )
    return models, seg_rows, np.asarray(e_rows), np.asarray(du_rows), per_pair


def _nominal(key: tuple[str, int], m: dict[str, np.ndarray], dt: float) -> NominalModel:
    A = m["A"].reshape(N_E, N_E)
    B = m["B"].reshape(N_E, N_DU)
    A_d, B_d = zoh(A, B, dt)
    return NominalModel(
        file=key[0], segment=key[1], A=A, B=B, A_d=A_d, B_d=B_d, dt=dt,
        r_feet_world=m["r"].reshape(2, 3), u_d=m["u_d"].copy(), mass=float(m["mass"][0]),
        inertia=m["inertia"].reshape(3, 3), target_offset_m=m["target_offset_m"].copy(),
    )


def load_dataset(
    paths: Sequence[str | Path], pair: str, val_fraction: float = 0.1, seed: int = 0, dt: float = CONTROL_DT
) -> Dataset:
    """Read ``paths`` (collect logs) and build the dataset of ``pair`` (``lfrh`` or ``rflh``).

    val_fraction: target share of samples held out, taken as whole segments drawn at random
    (seeded) until the share is reached (at least one segment; at least one stays for training);
    with a single segment, the last ``val_fraction`` of its samples (contiguous split).
    dt: control period of the discrete nominal model [s].
    Raises DatasetError (one line) for an unknown pair, no logs, a log without samples of the
    pair, a malformed message (shape, NaN, missing field), a segment without its model, or a
    foreign/damaged MCAP file (the ``LogError`` message).
    """
    if pair not in PAIRS:
        raise DatasetError(f"pair: {pair!r} is not one of {', '.join(PAIRS)}")
    if not 0.0 < val_fraction < 1.0:
        raise DatasetError(f"val_fraction: {val_fraction}, expected in (0, 1)")
    logs = [Path(p) for p in paths]
    if not logs:
        raise DatasetError("paths: no log files given, expected at least one collect .mcap")
    e_all: list[np.ndarray] = []
    du_all: list[np.ndarray] = []
    segments: list[tuple[tuple[str, int], np.ndarray]] = []  # (key, global row indices) in file order
    models: dict[tuple[str, int], dict[str, np.ndarray]] = {}
    other_pair = 0
    metadata: list[dict[str, str]] = []
    offset = 0
    for path in logs:
        seg_models, seg_rows, e, du, per_pair = _read_log(path, pair)
        try:
            metadata.append(read_metadata(path))
        except LogError as exc:
            raise DatasetError(str(exc)) from None
        other_pair += sum(n for p, n in per_pair.items() if p != pair)
        for seg, rows in seg_rows.items():
            key = (str(path), seg)
            if key in models:
                raise DatasetError(f"log {str(path)!r}: given twice, expected each log once")
            segments.append((key, offset + np.asarray(rows)))
            models[key] = seg_models[seg]
        e_all.append(e)
        du_all.append(du)
        offset += len(e)
    e = np.concatenate(e_all)
    du = np.concatenate(du_all)
    n = len(e)
    if n < 2 * MIN_SAMPLES_PER_SPLIT:
        raise DatasetError(f"pair {pair}: {n} samples, need at least {2 * MIN_SAMPLES_PER_SPLIT}")

    train_idx: np.ndarray
    val_idx: np.ndarray
    seg_train: tuple[tuple[str, int], ...]
    seg_val: tuple[tuple[str, int], ...]
    if len(segments) == 1:
        split = "contiguous"
        only = segments[0][1]
        n_val = min(max(MIN_SAMPLES_PER_SPLIT, int(round(val_fraction * n))), n - MIN_SAMPLES_PER_SPLIT)
        train_idx, val_idx = only[: n - n_val], only[n - n_val :]
        seg_train = seg_val = (segments[0][0],)
    else:
        split = "segment"
        order = np.random.default_rng(seed).permutation(len(segments))
        val_set: list[int] = []
        n_val = 0
        for i in order[:-1]:  # the last one drawn always stays for training
            if n_val >= val_fraction * n:
                break
            val_set.append(int(i))
            n_val += len(segments[i][1])
        val_mask = np.zeros(len(segments), dtype=bool)
        val_mask[val_set] = True
        train_idx = np.concatenate([rows for (_, rows), v in zip(segments, val_mask, strict=True) if not v])
        val_idx = np.concatenate([rows for (_, rows), v in zip(segments, val_mask, strict=True) if v])
        seg_train = tuple(k for (k, _), v in zip(segments, val_mask, strict=True) if not v)
        seg_val = tuple(k for (k, _), v in zip(segments, val_mask, strict=True) if v)
        for name, idx in (("training", train_idx), ("held-out", val_idx)):
            if len(idx) < MIN_SAMPLES_PER_SPLIT:
                raise DatasetError(
                    f"pair {pair}: {name} split has {len(idx)} samples, need at least {MIN_SAMPLES_PER_SPLIT}"
                )

    offsets = {k: float(np.linalg.norm(models[k]["target_offset_m"])) for k, _ in segments}
    nominal_key = min((k for k, _ in segments), key=lambda k: offsets[k])  # first on ties (file order)
    nominal = _nominal(nominal_key, models[nominal_key], dt)

    e_train, du_train, e_val, du_val = e[train_idx], du[train_idx], e[val_idx], du[val_idx]
    e_scale = SAFETY_BOX.copy()
    du_scale = output_scale(du_train)
    x_train, y_train = scale_dataset(e_train, du_train, e_scale, du_scale)
    x_val, y_val = scale_dataset(e_val, du_val, e_scale, du_scale)
    counts = {
        "files": len(logs),
        "split": split,
        "segments": len(segments),
        "segments_train": len(seg_train),
        "segments_val": len(seg_val),
        "samples": n,
        "samples_train": len(train_idx),
        "samples_val": len(val_idx),
        "samples_other_pair": other_pair,
        "nominal": {"file": nominal.file, "segment": nominal.segment,
                    "target_offset_norm_m": offsets[nominal_key]},
    }
    return Dataset(
        pair=pair, files=tuple(str(p) for p in logs),
        e_train=e_train, du_train=du_train, e_val=e_val, du_val=du_val,
        x_train=x_train, y_train=y_train, x_val=x_val, y_val=y_val,
        e_scale=e_scale, du_scale=du_scale, split=split,
        segments_train=seg_train, segments_val=seg_val, nominal=nominal,
        counts=json.loads(json.dumps(counts)), metadata=tuple(metadata),
    )
