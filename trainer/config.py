"""Typed training configuration, loadable from YAML (one-line errors: field, value, what is allowed).

Defaults follow the paper's Table IV (batch 512, Adam, ρ = 4000, η_NN = 2000, η_ROA = 100, at most
100 macro-iterations, stop at a relative Frobenius change < 0.08, ±10 % weight reuse) except:

* ``pretrain_epochs`` 2000 (Table IV: 100 000) with early stopping on a held-out share
  (``patience`` 50): on this shared 2-core CPU an epoch over 15 000 samples takes ≈ 0.13 s
  (≈ 0.7 s over the paper's 90 000), and the fit of a linear teacher stopped improving after
  ≈ 1300 epochs (held-out relative MSE 4.7e-4).
* ``admm_epochs`` 50 (Table IV: 1500-3000 per macro-iteration): each ADMM Adam step also
  evaluates the loop-transformed operator Ñ(W) (≈ 1.2 ms per 512-sample step here), so 1500
  epochs over 80 000 samples would be ≈ 5 min of Adam per macro-iteration, next to ≈ 35 s for
  its SDP. The weights are reused between macro-iterations (the paper's point); with 50 epochs
  the held-out MSE stayed within 2.3× of its pre-trained value over five macro-iterations.
* ``vbar_scale`` 0.125 fixed instead of a certificate search before ADMM: on the Go2 VBL model
  Clarabel fails on every NN certificate SDP and SCS needs ≈ 30 s per SDP, so the 13-point
  search would cost ≈ 7 min; on a pre-trained Go2 network that search gave log det Q1 = −21.1
  at s = 0.125, −31.2 at 0.0625 and no solution above. ``None`` restores the search.
* ``margin`` 1e-8 (certificate default 1e-6): at 500 Hz the Lyapunov slack of the teacher's
  own closed loop is ≈ (1 − 0.9937²) · min eig Q1 ≈ 2e-6, so a 1e-6 margin eats half of it and
  Clarabel returns "optimal_inaccurate" for the LQR ellipsoid; 1e-8 is above the solvers'
  accuracy (1e-9 gave a negative re-assembled eigenvalue) and leaves the slack intact.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from trainer.admm import AdmmConfig
from trainer.network import PretrainConfig, TrainError

KNOWN_SOLVERS = ("CLARABEL", "SCS")


class ConfigError(TrainError):
    """A bad training configuration (one line: field, value, what is allowed)."""


@dataclass(frozen=True)
class TrainConfig:
    """Everything ``trainer.pipeline.train`` needs besides the logs. Units: none unless stated."""

    # Dataset.
    val_fraction: float = 0.1  # share of samples held out, as whole segments
    # Phase 1: MSE pre-training.
    pretrain_epochs: int = 2000
    pretrain_lr: float = 1e-3
    patience: int = 50  # epochs without improvement on pre-training's early-stopping share
    batch_size: int = 512
    # Phase 2: ADMM with the LMI terms (Table IV).
    rho: float = 4000.0
    eta_nn: float = 2000.0
    eta_roa: float = 100.0
    admm_epochs: int = 50
    admm_lr: float = 1e-3
    max_iter: int = 100
    min_iter: int = 2
    tol: float = 0.08  # relative change of the Frobenius term that stops ADMM
    perturb: float = 0.1
    vbar_scale: float | None = 0.125
    # Certificate.
    margin: float = 1e-8
    solvers: tuple[str, ...] = ("CLARABEL", "SCS")
    n_verify: int = 4000
    seed: int = 0

    def __post_init__(self) -> None:
        if not 0.0 < self.val_fraction < 1.0:
            raise ConfigError(f"train config: val_fraction is {self.val_fraction}, expected in (0, 1)")
        if not self.margin >= 0.0:
            raise ConfigError(f"train config: margin is {self.margin}, expected >= 0")
        if self.n_verify < 1:
            raise ConfigError(f"train config: n_verify is {self.n_verify}, expected >= 1")
        if not self.solvers or any(s not in KNOWN_SOLVERS for s in self.solvers):
            raise ConfigError(
                f"train config: solvers is {list(self.solvers)}, "
                f"expected a non-empty list of {', '.join(KNOWN_SOLVERS)}"
            )
        try:  # the phase configs check their own fields; name ours in the message
            self.pretrain_config()
            self.admm_config()
        except TrainError as exc:
            raise ConfigError(f"train config: {_our_name(str(exc))}") from None

    def pretrain_config(self, progress: bool = False) -> PretrainConfig:
        return PretrainConfig(
            epochs=self.pretrain_epochs, lr=self.pretrain_lr, batch_size=self.batch_size,
            patience=self.patience, seed=self.seed, progress=progress,
        )

    def admm_config(self, progress: bool = False) -> AdmmConfig:
        return AdmmConfig(
            rho=self.rho, eta_nn=self.eta_nn, eta_roa=self.eta_roa, epochs=self.admm_epochs, lr=self.admm_lr,
            batch_size=self.batch_size, max_iter=self.max_iter, min_iter=self.min_iter, tol_rel=self.tol,
            perturb=self.perturb, margin=self.margin, vbar_scale=self.vbar_scale, solvers=tuple(self.solvers),
            seed=self.seed, progress=progress, final_certificate=False, n_verify=self.n_verify,
        )

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["solvers"] = list(self.solvers)
        return d

    @classmethod
    def from_dict(cls, data: Any, source: str = "train config") -> TrainConfig:
        """Build from a mapping of field -> value (YAML types); unknown fields and wrong types refused."""
        if data is None:
            data = {}
        if not isinstance(data, dict):
            raise ConfigError(f"{source}: top level is {type(data).__name__}, expected a mapping of fields")
        fields = {f.name: f for f in dataclasses.fields(cls)}
        kwargs: dict[str, Any] = {}
        for key, value in data.items():
            if key not in fields:
                raise ConfigError(f"{source}: unknown field {key!r}; allowed: {', '.join(fields)}")
            kwargs[key] = _coerce(source, key, value, cls.__dataclass_fields__[key].default)
        try:
            return cls(**kwargs)
        except ConfigError as exc:
            raise ConfigError(str(exc).replace("train config", source, 1)) from None

    @classmethod
    def from_yaml(cls, path: str | Path) -> TrainConfig:
        path = Path(path)
        source = f"train config {str(path)!r}"
        try:
            text = path.read_text()
        except OSError as exc:
            raise ConfigError(f"{source}: cannot be read ({exc.strerror or exc})") from None
        try:
            data = yaml.safe_load(text)
        except yaml.YAMLError as exc:
            mark = getattr(exc, "problem_mark", None)
            at = f" at line {mark.line + 1}" if mark is not None else ""
            raise ConfigError(f"{source}: not valid YAML{at} ({getattr(exc, 'problem', None) or exc})") from None
        return cls.from_dict(data, source)


_RENAME = {"epochs": "pretrain_epochs or admm_epochs", "lr": "pretrain_lr or admm_lr", "tol_rel": "tol"}


def _our_name(msg: str) -> str:
    head, _, rest = msg.partition(":")
    return f"{_RENAME.get(head, head)}:{rest}" if rest else msg


def _coerce(source: str, key: str, value: Any, default: Any) -> Any:
    where = f"{source}: field {key}"
    if key == "solvers":
        if isinstance(value, str):
            value = [value]
        if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
            raise ConfigError(f"{where} is {value!r}, expected a list of solver names ({', '.join(KNOWN_SOLVERS)})")
        return tuple(v.upper() for v in value)
    if key == "vbar_scale" and value is None:
        return None
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise ConfigError(f"{where} is {value!r}, expected true or false")
        return value
    if isinstance(default, int):
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where} is {value!r}, expected an integer")
        return value
    if isinstance(default, float) or key == "vbar_scale":
        if isinstance(value, str):  # YAML 1.1 reads 1e-8 (no dot) as a string
            try:
                value = float(value)
            except ValueError:
                pass
        if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
            kind = "a finite number or null (search)" if key == "vbar_scale" else "a finite number"
            raise ConfigError(f"{where} is {value!r}, expected {kind}")
        return float(value)
    return value
