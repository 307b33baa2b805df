"""Typed training configuration, loadable from YAML (one-line errors: field, value, what is allowed).

Defaults follow the paper's Table IV (batch 512, Adam, ρ = 4000, η_NN = 2000, η_ROA = 100, at most
100 macro-iterations, stop at a relative Frobenius change < 0.08, ±10 % weight reuse) except:

* ``pretrain_epochs`` 2000 (Table IV: 100 000) with early stopping on a held-out share
  (``patience`` 50): on this shared 2-core CPU an epoch over 15 000 samples takes ≈ 0.13 s
  (≈ 0.7 s over the paper's 90 000), and the fit of a linear teacher stopped improving after
  ≈ 1300 epochs (held-out relative MSE 4.7e-4).
* ``admm_batch_size`` 0: each ADMM Adam step takes the whole training set (Table IV: 512). The
  network is 12-10-10-6, so a full-batch step over 80 000 samples costs a few milliseconds and
  Table IV's 1500 epochs per macro-iteration run in seconds; the Frobenius curve saved with every
  model (``<pair>_frobenius.png``, ``meta.admm.frobenius``) shows where the 0.08 criterion is met.
* ``s1``, ``s2`` (the layer scales of the sector bounds, ``trainer.roa.sectors``): None searches
  them by a certificate of the pre-trained network, and ADMM and the final certificate then use
  the scales found, so the shipped certificate is the one the network was trained for.
* ``init_model``: a model file (``.npz``) whose weights start ADMM instead of pre-training (its
  output layer rescaled to this dataset's du_scale, so the start is the same function); the file
  and its sha256 are recorded in the new model's metadata.
* ``sigma`` 0.01 /s, ``eps`` 0.01: the decay built into the LMI (``trainer.roa``); a certificate
  counts when its recovered decay rate is at least half of sigma.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from trainer.admm import AdmmConfig
from trainer.certificate import CertificateError
from trainer.network import PretrainConfig, TrainError
from trainer.roa import RoaConfig

KNOWN_SOLVERS = ("CLARABEL", "SCS")


class ConfigError(TrainError):
    """A bad training configuration (one line: field, value, what is allowed)."""


@dataclass(frozen=True)
class TrainConfig:
    """Everything ``trainer.pipeline.train`` needs besides the logs. Units: none unless stated."""

    # Dataset.
    val_fraction: float = 0.1  # share of samples held out, as whole segments
    # Start: a model file whose weights replace pre-training (a warm start; "" pre-trains).
    init_model: str = ""
    # Phase 1: MSE pre-training.
    pretrain_epochs: int = 2000
    pretrain_lr: float = 1e-3
    patience: int = 50  # epochs without improvement on pre-training's early-stopping share
    batch_size: int = 512
    # Phase 2: ADMM with the LMI terms (Table IV).
    rho: float = 4000.0
    eta_nn: float = 2000.0
    eta_roa: float = 100.0
    admm_epochs: int = 1500
    admm_lr: float = 1e-3
    admm_batch_size: int = 0  # 0: the whole training set per Adam step
    max_iter: int = 100
    min_iter: int = 2
    tol: float = 0.08  # relative change of the Frobenius term that stops ADMM
    perturb: float = 0.1
    s1: float | None = None  # first-layer sector scale; None: searched (with s2) on the pre-trained weights
    s2: float | None = None  # second-layer sector scale
    # Certificate (trainer.roa).
    sigma: float = 0.01  # decay rate built into the LMI [1/s]
    eps: float = 0.01  # slack on the sector multipliers' block
    solvers: tuple[str, ...] = ("CLARABEL", "SCS")
    n_verify: int = 4000
    seed: int = 0

    def __post_init__(self) -> None:
        if not 0.0 < self.val_fraction < 1.0:
            raise ConfigError(f"train config: val_fraction is {self.val_fraction}, expected in (0, 1)")
        if (self.s1 is None) != (self.s2 is None):
            raise ConfigError(f"train config: s1, s2 are {self.s1}, {self.s2}, expected both set or both null")
        if self.n_verify < 1:
            raise ConfigError(f"train config: n_verify is {self.n_verify}, expected >= 1")
        if not self.solvers or any(s not in KNOWN_SOLVERS for s in self.solvers):
            raise ConfigError(
                f"train config: solvers is {list(self.solvers)}, "
                f"expected a non-empty list of {', '.join(KNOWN_SOLVERS)}"
            )
        try:  # the phase configs check their own fields; name ours in the message
            self.pretrain_config()
            self.admm_config(roa=self.roa_config())
        except TrainError as exc:
            raise ConfigError(f"train config: {_our_name(str(exc))}") from None

    def pretrain_config(self, progress: bool = False) -> PretrainConfig:
        return PretrainConfig(
            epochs=self.pretrain_epochs, lr=self.pretrain_lr, batch_size=self.batch_size,
            patience=self.patience, seed=self.seed, progress=progress,
        )

    @property
    def scales(self) -> tuple[float, float] | None:
        return None if self.s1 is None or self.s2 is None else (self.s1, self.s2)

    def roa_config(self, dt: float = 0.002) -> RoaConfig:
        try:
            return RoaConfig(sigma=self.sigma, eps=self.eps, dt=dt, solvers=tuple(self.solvers),
                             n_verify=self.n_verify, seed=self.seed)
        except CertificateError as exc:
            raise ConfigError(f"train config: {exc}") from None

    def admm_config(self, progress: bool = False, roa: RoaConfig | None = None) -> AdmmConfig:
        return AdmmConfig(
            rho=self.rho, eta_nn=self.eta_nn, eta_roa=self.eta_roa, epochs=self.admm_epochs, lr=self.admm_lr,
            batch_size=self.admm_batch_size, max_iter=self.max_iter, min_iter=self.min_iter, tol_rel=self.tol,
            perturb=self.perturb, scales=self.scales, roa=self.roa_config() if roa is None else roa,
            seed=self.seed, progress=progress, final_certificate=False,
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
    if key in ("s1", "s2") and value is None:
        return None
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise ConfigError(f"{where} is {value!r}, expected true or false")
        return value
    if isinstance(default, int):
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where} is {value!r}, expected an integer")
        return value
    if isinstance(default, float) or key in ("s1", "s2"):
        if isinstance(value, str):  # YAML 1.1 reads 1e-8 (no dot) as a string
            try:
                value = float(value)
            except ValueError:
                pass
        if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
            kind = "a finite number or null (search)" if key in ("s1", "s2") else "a finite number"
            raise ConfigError(f"{where} is {value!r}, expected {kind}")
        return float(value)
    return value
