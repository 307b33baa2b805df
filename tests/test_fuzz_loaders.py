"""Fuzz every loader of outside input: only the package's own one-line error may escape.

| loader | input | may raise |
|---|---|---|
| ``go2.wire.Receiver("state"/"command").accept`` | arbitrary frames | nothing: fuzzed in ``tests/test_wire_fuzz.py`` |
| ``go2.scenario.load_scenario`` | arbitrary YAML files, ``--set`` strings | ``ScenarioError`` |
| ``go2.mcaplog.read_messages`` (and ``read_metadata``) | mutated MCAP bytes | ``LogError`` |
| ``controller.nn_policy.load_model`` | mutated ``.npz`` files | ``ModelError`` |
| ``ultraslow report`` | a run folder with a mutated ``sim_summary.json`` | exit 0, or 2 with one line |
"""

from __future__ import annotations

import importlib
import importlib.util
import io
import json
import string
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

import go2.mcaplog as mcaplog
from go2.mcaplog import LogError, McapLog, read_messages
from go2.scenario import ScenarioError, builtin_names, load_scenario, scenario_to_dict
from tools.cli import app

REPO = Path(__file__).resolve().parents[1]
SETTINGS = settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@pytest.fixture(scope="module")
def workdir() -> Iterator[Path]:
    with tempfile.TemporaryDirectory(prefix="fuzz-loaders-") as d:
        yield Path(d)


# ---- generic mutations ---------------------------------------------------------------------
_KINDS = ["flip", "set", "overwrite", "insert", "delete", "truncate", "repeat"]
#: One byte-level edit: (kind, position, payload, length, bit). Positions wrap around the data,
#: so a falsifying example prints as a few small tuples, not as the whole file.
edits = st.lists(
    st.tuples(st.sampled_from(_KINDS), st.integers(0, 2**20), st.binary(min_size=1, max_size=16),
              st.integers(1, 256), st.integers(0, 7)),
    min_size=1, max_size=5,
)


def mutate(base: bytes, ops: list[tuple[str, int, bytes, int, int]]) -> bytes:
    """``base`` with ``ops`` applied: flips, overwrites, inserts, deletions, cuts, repeats."""
    data = bytearray(base)
    for kind, pos, payload, length, bit in ops:
        at = pos % len(data) if data else 0
        if kind == "flip" and data:
            data[at] ^= 1 << bit
        elif kind == "set" and data:
            data[at] = (0x00, 0xFF, 0x7F, 0x80, 0x01)[bit % 5]
        elif kind == "overwrite":
            data[at : at + len(payload)] = payload
        elif kind == "insert":
            data[at:at] = payload
        elif kind == "delete":
            del data[at : at + length]
        elif kind == "truncate":
            del data[at:]
        elif kind == "repeat":
            data[at:at] = data[at : at + length]
    return bytes(data)


_json_scalars = st.none() | st.booleans() | st.integers(-(2**70), 2**70) | st.floats() | st.text(max_size=12)
json_values = st.recursive(
    _json_scalars,
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4),
    max_leaves=12,
)


# ---- scenarios: YAML files and --set strings -------------------------------------------------
def _builtin_texts() -> list[str]:
    return [(REPO / "go2" / "scenarios" / f"{n}.yaml").read_text() for n in builtin_names()]


def _schema_keys() -> list[str]:
    """Every dotted key of a resolved scenario (the names a --set may use), plus list items."""
    keys: list[str] = []

    def walk(obj: Any, prefix: str) -> None:
        if isinstance(obj, dict):
            for k, v in obj.items():
                keys.append(prefix + k)
                walk(v, prefix + k + ".")

    walk(scenario_to_dict(load_scenario("pegs")), "")
    return keys + ["pushes.0.t_s", "pushes[0].force_n", "terrain.patches.0.x", "pegs.list.0.radius", "pegs.list[1].z"]


def _yaml_docs() -> st.SearchStrategy[str]:
    scenario_like = st.fixed_dictionaries(
        {}, optional={k.split(".")[0]: json_values for k in _schema_keys() if "." not in k and "[" not in k}
    )
    return (
        st.text(max_size=300)
        | st.builds(lambda v: yaml.safe_dump(v, allow_unicode=True), json_values | scenario_like)
        | st.builds(lambda t, ops: mutate(t.encode(), ops).decode("utf-8", "replace"),
                    st.sampled_from(_builtin_texts()), edits)
        | st.sampled_from(["&a [*a]", "a: &x\n  b: *x\n", "!!python/object:os.system {}", "- - - - - - [", "{" * 500,
                           "seed: 1e400", "duration_s: .nan", "terrain: {kind: flat, friction: -.inf}"])
    )


@SETTINGS
@given(text=_yaml_docs(), raw=st.booleans(), junk=st.binary(max_size=64))
def test_load_scenario_on_arbitrary_yaml_files_raises_only_scenario_error(
    workdir: Path, text: str, raw: bool, junk: bytes
) -> None:
    path = workdir / "scenario.yaml"
    path.write_bytes(junk if raw else text.encode("utf-8", "surrogatepass"))
    try:
        sc = load_scenario(str(path))
    except ScenarioError as exc:
        assert "\n" not in str(exc).strip(), str(exc)
    else:
        scenario_to_dict(sc)  # whatever loads can be written back out


def _set_strings() -> st.SearchStrategy[str]:
    value = st.builds(lambda v: yaml.safe_dump(v, default_flow_style=True).strip(), json_values) | st.text(max_size=40)
    key = st.sampled_from(_schema_keys()) | st.text(alphabet=string.ascii_letters + "._[]0123456789-", max_size=20)
    return st.builds(lambda k, v: f"{k}={v}", key, value) | st.text(max_size=60)


@SETTINGS
@given(name=st.sampled_from(builtin_names()), sets=st.lists(_set_strings(), min_size=1, max_size=4),
       seed=st.none() | st.integers(-(2**70), 2**70))
def test_load_scenario_on_arbitrary_set_strings_raises_only_scenario_error(
    name: str, sets: list[str], seed: int | None
) -> None:
    try:
        sc = load_scenario(name, sets, seed=seed)
    except ScenarioError as exc:
        assert "\n" not in str(exc).strip(), str(exc)
    else:
        scenario_to_dict(sc)


# ---- MCAP logs ------------------------------------------------------------------------------
def _small_log() -> bytes:
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "small.mcap"
        with McapLog(p, flush_every_s=0.02, metadata={"clock": "lockstep"}) as log:
            for k in range(60):
                log.write("/sim/truth", k / 500, {"t": k / 500, "base_pos": [0.0, 0.0, 0.3], "ok": True, "s": "x"})
                if k % 20 == 0:
                    log.write("/lowcmd", k / 500, {"seq": k, "kp": [20.0] * 12})
        return p.read_bytes()


SMALL_LOG = _small_log()


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(ops=edits)
def test_read_messages_on_mutated_mcap_raises_only_log_error(workdir: Path, ops: list) -> None:
    path = workdir / "mutated.mcap"
    path.write_bytes(mutate(SMALL_LOG, ops))
    try:
        for topic, t, msg in read_messages(path):
            assert isinstance(topic, str) and isinstance(t, float) and isinstance(msg, dict)
    except LogError as exc:
        assert "\n" not in str(exc), str(exc)
    if hasattr(mcaplog, "read_metadata"):
        try:
            meta = mcaplog.read_metadata(path)
        except LogError as exc:
            assert "\n" not in str(exc), str(exc)
        else:
            assert isinstance(meta, dict)


# ---- neural-network models --------------------------------------------------------------------
def _nn_policy() -> Any:
    if importlib.util.find_spec("controller.nn_policy") is None:
        pytest.skip("controller/nn_policy.py does not exist yet: load_model is fuzzed once it does")
    mod = importlib.import_module("controller.nn_policy")
    for name in ("load_model", "save_model", "ModelError", "TanhPolicy"):
        if not hasattr(mod, name):
            pytest.skip(f"controller.nn_policy has no {name} yet: load_model is fuzzed once it does")
    return mod


class _Blob(bytes):
    """Bytes that hypothesis reports by size, not by content."""

    def __repr__(self) -> str:
        return f"<{len(self)} bytes>"


@pytest.fixture(scope="module")
def model_bytes(workdir: Path) -> bytes:
    nn = _nn_policy()
    rng = np.random.default_rng(0)
    shapes = nn.MODEL_SHAPES if hasattr(nn, "MODEL_SHAPES") else {}
    w = {k: rng.normal(0, 0.3, s) if not k.endswith("scale") else np.ones(s) for k, s in shapes.items()}
    policy = nn.TanhPolicy(w["W1"], w["W2"], w["W3"], w["e_scale"], w["du_scale"])
    path = nn.save_model(workdir / "model.npz", policy, {"rho": 1.0}, {"pair": "lfrh"})
    nn.load_model(path)  # the unmutated file loads
    return _Blob(path.read_bytes())


def _check_load_model(nn: Any, path: Path) -> None:
    try:
        policy, cert, meta = nn.load_model(path)
    except nn.ModelError as exc:
        assert "\n" not in str(exc), str(exc)
    else:
        assert isinstance(cert, dict) and isinstance(meta, dict)
        policy(np.zeros(policy.n_x))


@SETTINGS
@given(ops=edits)
def test_load_model_on_mutated_npz_raises_only_model_error(workdir: Path, model_bytes: bytes, ops: list) -> None:
    nn = _nn_policy()
    path = workdir / "mutated.npz"
    path.write_bytes(mutate(model_bytes, ops))
    _check_load_model(nn, path)


def test_load_model_on_a_zip_version_it_cannot_read(workdir: Path, model_bytes: bytes) -> None:
    """Found by the fuzz test above: a damaged "version needed to extract" field (6.4) made
    zipfile raise NotImplementedError from np.load."""
    nn = _nn_policy()
    blob = bytearray(model_bytes)
    cd = blob.find(b"PK\x01\x02")  # the first central directory entry
    assert cd > 0
    blob[cd + 6 : cd + 8] = (64).to_bytes(2, "little")
    path = workdir / "version.npz"
    path.write_bytes(bytes(blob))
    with pytest.raises(nn.ModelError, match="not a readable .npz model file"):
        nn.load_model(path)


_arrays = st.sampled_from(["W1", "W2", "W3", "e_scale", "du_scale", "info_json"])


@SETTINGS
@given(
    drop=st.sets(_arrays, max_size=2),
    replace=st.dictionaries(
        _arrays,
        st.one_of(
            st.builds(lambda s: np.zeros(s), st.lists(st.integers(0, 13), max_size=3).map(tuple)),
            st.sampled_from([np.array(np.nan), np.array("x"), np.array([1, 2], dtype=np.int32),
                             np.array([[np.inf] * 12] * 10), np.zeros((10, 12), dtype=np.float32)]),
            st.builds(lambda v: np.array(json.dumps(v)), json_values),
            st.builds(lambda v: np.array(json.dumps({"format": "x", "version": v, "pair": v, "meta": v})), json_values),
        ),
        max_size=2,
    ),
)
def test_load_model_on_wrong_arrays_raises_only_model_error(
    workdir: Path, model_bytes: bytes, drop: set[str], replace: dict[str, np.ndarray]
) -> None:
    nn = _nn_policy()
    with np.load(io.BytesIO(model_bytes), allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    info = json.loads(str(arrays["info_json"]))
    arrays.update(replace)
    for k in drop:
        arrays.pop(k, None)
    if not replace and not drop:
        info["meta"] = ["not", "a", "dict"]
        arrays["info_json"] = np.array(json.dumps(info))
    path = workdir / "wrong.npz"
    np.savez(path, **arrays)
    _check_load_model(nn, path)


# ---- ultraslow report with a mutated sim_summary.json ----------------------------------------
def _summary_run(root: Path) -> tuple[Path, bytes]:
    run = root / "run"
    run.mkdir(exist_ok=True)
    with McapLog(run / "truth.mcap") as log:
        for k in range(100):
            t = k / 500
            log.write("/sim/truth", t, {
                "seq": k, "t": t, "base_pos": [0.0, 0.0, 0.3], "base_quat": [1.0, 0.0, 0.0, 0.0],
                "base_linvel": [0.0] * 3, "base_angvel": [0.0] * 3, "com_pos": [0.0, 0.0, 0.3],
                "feet_pos": [[0.19, -0.14, 0.02]] * 4, "feet_contact": [True] * 4, "nonfoot_contact": False,
                "damping": False,
            })
    summary = {
        "sim_s": 0.198, "wall_s": 0.2, "ticks": 100, "realtime_factor": 0.99, "stop_reason": "duration",
        "counters": {"commands_applied": 100, "watchdog_ticks": 0, "watchdog_events": 0, "deadline_misses": 0},
        "frames_dropped": {"bad_crc": 0, "stale_seq": 0},
    }
    (run / "controller_summary.json").write_text(json.dumps({"policy": "stand", "frames_dropped": {"bad_crc": 0}}))
    return run, _Blob(json.dumps(summary, indent=2).encode())


@st.composite
def _mutated_summary(draw: st.DrawFn, base: bytes) -> bytes:
    kind = draw(st.sampled_from(["bytes", "value", "field"]))
    if kind == "bytes":
        return mutate(base, draw(edits))
    if kind == "value":
        return json.dumps(draw(json_values)).encode()
    doc = json.loads(base)
    path = draw(st.sampled_from([("ticks",), ("wall_s",), ("realtime_factor",), ("counters",),
                                 ("counters", "deadline_misses"), ("counters", "watchdog_events"),
                                 ("frames_dropped",), ("frames_dropped", "bad_crc")]))
    target = doc
    for k in path[:-1]:
        target = target[k]
    target[path[-1]] = draw(json_values)
    return json.dumps(doc).encode()


@pytest.fixture(scope="module")
def summary_run(workdir: Path) -> tuple[Path, bytes]:
    return _summary_run(workdir)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_report_on_mutated_sim_summary_exits_0_or_2_with_one_line(
    summary_run: tuple[Path, bytes], data: st.DataObject
) -> None:
    run, base = summary_run
    (run / "sim_summary.json").write_bytes(data.draw(_mutated_summary(base)))
    res = CliRunner().invoke(app, ["report", str(run), "--json"])
    assert res.exception is None or isinstance(res.exception, SystemExit), repr(res.exception)
    assert res.exit_code in (0, 2), (res.exit_code, res.stdout, res.stderr)
    if res.exit_code == 2:
        lines = res.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error: "), res.stderr
    else:
        json.loads(res.stdout)


def test_report_accepts_the_unmutated_summary(summary_run: tuple[Path, bytes]) -> None:
    run, base = summary_run
    (run / "sim_summary.json").write_bytes(base)
    res = CliRunner().invoke(app, ["report", str(run), "--json"])
    assert res.exit_code == 0, res.stderr
    assert json.loads(res.stdout)["wall_s"] == 0.2
