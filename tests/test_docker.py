"""docker/: the compose file, the Dockerfile and the router config, checked without a Docker engine.

The compose file is parsed with PyYAML; every ``ultraslow`` command line in it is checked
against the CLI (``--help`` and click's own parser), and every service's command line is then
run as it is, outside a container: container addresses become free loopback ports, volumes
become temporary folders, ``--duration`` becomes short, and the router is a Zenoh router
session opened from ``docker/zenoh-router.json5`` itself. The collect and train chain runs
whole in the slow suite; its short version runs collect and checks that ``train`` takes the
folder collect wrote. The Dockerfile's offline install is the same pip commands, run here
against a wheel folder (tests/test_docker.py::test_offline_install_from_a_wheel_folder, slow).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import pytest
import yaml
import zenoh
from typer.main import get_command

from go2.mcaplog import read_messages
from go2.scenario import load_scenario
from tools.cli import app

REPO = Path(__file__).resolve().parents[1]
DOCKER = REPO / "docker"
COMPOSE = DOCKER / "compose.yaml"
DOCKERFILE = DOCKER / "Dockerfile"
ROUTER_CONFIG = DOCKER / "zenoh-router.json5"
EXPECTED_SERVICES = {"zenoh-router", "sim", "controller", "collect", "trainer"}
ROLE_OF = {"sim": "sim", "controller": "controller", "collect": "collect", "trainer": "train"}
RUN_S = 2.0  # simulated seconds of each translated run
ROUTER_ENV = {"ZENOH_PEER": "zenoh-router"}  # the controller through the router (profile router)
_VAR = re.compile(r"\$\{(\w+)(:?-)?([^}]*)\}")
_ENDPOINT = re.compile(r"tcp/(\[[^\]]*\]|[^:/\[\]]+):(\d+)")


# ---- helpers -------------------------------------------------------------------------------
def _compose() -> dict[str, Any]:
    return yaml.safe_load(COMPOSE.read_text())


def _interpolate(text: str, env: dict[str, str] | None = None) -> str:
    """Compose's ``${VAR:-default}`` with ``env``, else the defaults (a variable without one is an error)."""

    def sub(m: re.Match[str]) -> str:
        if env and m.group(1) in env:
            return env[m.group(1)]
        if m.group(2) is None:
            raise AssertionError(f"compose variable ${{{m.group(1)}}} has no default: write ${{{m.group(1)}:-value}}")
        return m.group(3)

    return _VAR.sub(sub, text)


def _command(svc: dict[str, Any], env: dict[str, str] | None = None) -> list[str]:
    cmd = svc.get("command")
    assert isinstance(cmd, list) and all(isinstance(a, str) for a in cmd), f"command must be a list of strings: {cmd!r}"
    return [_interpolate(a, env) for a in cmd]


def _ultraslow_services() -> list[str]:
    return [name for name, svc in _compose()["services"].items() if (svc.get("command") or [None])[0] == "ultraslow"]


def _flags(cmd: list[str]) -> list[str]:
    return [a.split("=", 1)[0] for a in cmd if a.startswith("--")]


def _option(cmd: list[str], flag: str) -> str | None:
    return cmd[cmd.index(flag) + 1] if flag in cmd else None


def _replace_option(cmd: list[str], flag: str, value: str) -> list[str]:
    out = list(cmd)
    if flag in out:
        out[out.index(flag) + 1] = value
    else:
        out += [flag, value]
    return out


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _ultraslow_exe() -> list[str]:
    exe = Path(sys.executable).parent / "ultraslow"
    if exe.is_file():
        return [str(exe)]
    found = shutil.which("ultraslow")
    return [found] if found else [sys.executable, "-m", "tools.cli"]


def _help(*args: str) -> str:
    env = dict(os.environ, COLUMNS="250", TERM="dumb", NO_COLOR="1")
    res = subprocess.run(
        [*_ultraslow_exe(), *args, "--help"], cwd=REPO, capture_output=True, text=True, env=env, timeout=60
    )
    assert res.returncode == 0, res.stdout + res.stderr
    return res.stdout


def _dockerfile_stages() -> dict[str, dict[str, Any]]:
    """Stages of the Dockerfile: name -> {"base": ..., "lines": [instructions]} (continuations joined)."""
    text = re.sub(r"\\\n", " ", DOCKERFILE.read_text())
    stages: dict[str, dict[str, Any]] = {}
    current: dict[str, Any] | None = None
    for raw in text.splitlines():
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        m = re.match(r"FROM\s+(\S+)(?:\s+AS\s+(\S+))?", line, re.IGNORECASE)
        if m:
            current = {"base": m.group(1), "lines": []}
            stages[m.group(2) or f"stage{len(stages)}"] = current
        elif current is not None:
            current["lines"].append(line)
    return stages


def _stage_chain(stages: dict[str, dict[str, Any]], name: str) -> list[str]:
    chain = [name]
    while stages[chain[-1]]["base"] in stages:
        chain.append(stages[chain[-1]]["base"])
    return chain


def _pin(package: str) -> str:
    for line in (REPO / "constraints.txt").read_text().splitlines():
        name, _, version = line.partition("==")
        if name.strip().lower() == package:
            return version.strip()
    raise AssertionError(f"{package} is not pinned in constraints.txt")


# ---- the files -----------------------------------------------------------------------------
def test_expected_services_exist_with_their_commands() -> None:
    services = _compose()["services"]
    assert EXPECTED_SERVICES <= services.keys(), f"missing: {EXPECTED_SERVICES - services.keys()}"
    for name in ("sim", "controller", "collect", "trainer"):
        cmd = _command(services[name])
        assert cmd[:2] == ["ultraslow", ROLE_OF[name]], f"{name}: {cmd}"
    # `up sim controller` returns when both end: nothing it starts runs for ever.
    assert "router" in services["zenoh-router"].get("profiles", [])
    assert "zenoh-router" not in (services["controller"].get("depends_on") or [])
    assert "zenoh-router" not in (services["sim"].get("depends_on") or [])
    # The trainer trains on what the collect service writes, after it finished.
    collect_out = _option(_command(services["collect"]), "--out")
    assert _command(services["trainer"])[2] == collect_out
    assert services["trainer"]["depends_on"]["collect"]["condition"] == "service_completed_successfully"
    assert services["zenoh-router"].get("command"), "the router needs its config file on the command line"
    # The control processes may raise their Zenoh I/O threads to SCHED_FIFO (--io-priority).
    for name in ("sim", "controller", "collect", "sim-can", "controller-can"):
        assert "SYS_NICE" in services[name].get("cap_add", []), name
        assert services[name].get("ulimits", {}).get("rtprio", 0) >= 10, name


def test_images_build_refs_volumes_and_networks_exist() -> None:
    doc = _compose()
    stages = _dockerfile_stages()
    declared_volumes = set(doc.get("volumes") or {})
    declared_networks = set(doc.get("networks") or {})
    for name, svc in doc["services"].items():
        build = svc.get("build")
        if build is not None:
            context = (DOCKER / build["context"]).resolve()
            assert context.is_dir(), f"{name}: build context {context} does not exist"
            dockerfile = context / build.get("dockerfile", "Dockerfile")
            assert dockerfile.resolve() == DOCKERFILE.resolve(), f"{name}: dockerfile {dockerfile}"
            assert build.get("target") in stages, f"{name}: target {build.get('target')!r} not in {sorted(stages)}"
        else:
            assert svc.get("image"), f"{name}: neither image nor build"
        for vol in svc.get("volumes") or []:
            src = vol.split(":")[0]
            if src.startswith((".", "/")):
                assert (DOCKER / src).exists(), f"{name}: bind mount source {src} does not exist"
            else:
                assert src in declared_volumes, f"{name}: volume {src!r} not declared at the top level"
        for net in svc.get("networks") or []:
            assert net in declared_networks, f"{name}: network {net!r} not declared"
    router = doc["services"]["zenoh-router"]
    image, _, tag = router["image"].partition(":")
    assert image == "eclipse/zenoh"
    assert tag == _pin("eclipse-zenoh"), f"router {tag!r} should match the Python zenoh {_pin('eclipse-zenoh')}"
    mounted = {v.split(":")[1] for v in router["volumes"]}
    assert router["command"][-1] in mounted and router["command"][-2] == "-c"
    assert any(v.split(":")[0] == "./zenoh-router.json5" for v in router["volumes"])


def test_dockerfile_pins_installs_and_keeps_torch_out_of_the_runtime() -> None:
    stages = _dockerfile_stages()
    base_chain = _stage_chain(stages, "runtime")
    assert stages[base_chain[-1]]["base"] in ("python:3.11-slim", "${PYTHON_IMAGE}")
    assert re.search(r"^ARG PYTHON_IMAGE=python:3\.11-slim$", DOCKERFILE.read_text(), re.MULTILINE)
    for stage in stages.values():
        for line in stage["lines"]:
            m = re.match(r"COPY\s+(?!--from)(.+)", line)
            if m:
                *sources, _dest = m.group(1).split()
                for src in sources:
                    assert (REPO / src).exists(), f"COPY source {src} does not exist in the build context"
            for install in re.findall(r"pip install[^&;]*", line):
                assert "-c constraints.txt" in install, f"unpinned install: {install}"
    runtime_text = " ".join(line for s in base_chain for line in stages[s]["lines"])
    assert "torch" not in runtime_text.replace("find_spec('torch')", ""), "the runtime image must not install torch"
    assert "[train]" not in runtime_text
    trainer_text = " ".join(stages["trainer"]["lines"])
    assert f"torch=={_pin('torch')}" in trainer_text and "requirements.py pyproject.toml train" in trainer_text
    assert "download.pytorch.org/whl/cpu" in DOCKERFILE.read_text()
    for name in ("sim", "controller"):
        assert _compose()["services"][name]["build"]["target"] == "runtime"
    assert _compose()["services"]["trainer"]["build"]["target"] == "trainer"


def test_router_config_is_a_valid_zenoh_router_config_and_matches_the_services() -> None:
    conf = zenoh.Config.from_file(str(ROUTER_CONFIG))
    assert json.loads(conf.get_json("mode")) == "router"
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    listen = json.loads(conf.get_json("listen/endpoints"))
    connect = json.loads(conf.get_json("connect/endpoints"))
    services = _compose()["services"]
    sim_ep = _option(_command(services["sim"]), "--endpoint")
    ctl_ep = _option(_command(services["controller"], ROUTER_ENV), "--endpoint")
    assert sim_ep is not None and ctl_ep is not None
    sim_port = _ENDPOINT.fullmatch(sim_ep).group(2)  # type: ignore[union-attr]
    assert f"tcp/sim:{sim_port}" in connect, f"router must connect to the simulator's listener {sim_ep}: {connect}"
    host, port = _ENDPOINT.fullmatch(ctl_ep).groups()  # type: ignore[union-attr]
    assert host == "zenoh-router" and any(e.endswith(f":{port}") for e in listen)
    assert f"{port}:{port}/tcp" in services["zenoh-router"]["ports"]
    # Retry for ever (the simulator starts after the router); 0 would try once only.
    assert json.loads(conf.get_json("connect/timeout_ms")) == -1


@pytest.mark.parametrize("service", _ultraslow_services())
def test_service_command_is_a_real_command_with_accepted_options(service: str) -> None:
    cmd = _command(_compose()["services"][service])
    sub = cmd[1]
    group: Any = get_command(app)  # typer's click group (typer vendors click)
    if sub not in group.commands:
        assert sub == "train", f"{service}: `ultraslow {sub}` is not a command; allowed: {sorted(group.commands)}"
        pytest.skip("`ultraslow train` is not implemented yet (trainer issue); its compose line is checked once it is")
    assert re.search(rf"\b{re.escape(sub)}\b", _help()), f"`ultraslow --help` does not list {sub}"
    text = _help(sub)
    for flag in _flags(cmd[2:]):
        found = re.search(rf"(?<![\w-]){re.escape(flag)}(?![\w-])", text)
        assert found, f"{service}: {flag} not in `ultraslow {sub} --help`"
    # click's own parser: every option exists and every value converts to its type.
    ctx = group.commands[sub].make_context(sub, list(cmd[2:]))
    if "scenario" in ctx.params:
        load_scenario(ctx.params["scenario"], ctx.params.get("set_") or ())


# ---- the command lines, run outside a container --------------------------------------------
class _Translator:
    """Container addresses -> free loopback ports, volume targets -> folders under ``root``."""

    def __init__(
        self, services: dict[str, Any], names: list[str], root: Path, env: dict[str, str] | None = None
    ) -> None:
        self.services, self.root, self.env = services, root, env
        self.ports: dict[tuple[str, int], int] = {}
        for name in names:
            ep = _option(_command(services[name], env), "--endpoint")
            m = _ENDPOINT.fullmatch(ep or "")
            if m and m.group(1) in ("0.0.0.0", "[::]"):
                self.listen(name, int(m.group(2)), host_network=services[name].get("network_mode") == "host")

    def listen(self, name: str, port: int, host_network: bool = False) -> int:
        free = _free_port()
        self.ports[(name, port)] = free
        if host_network:
            self.ports[("127.0.0.1", port)] = self.ports[("localhost", port)] = free
        return free

    def endpoint(self, name: str, ep: str) -> str:
        m = _ENDPOINT.fullmatch(ep)
        assert m, f"{name}: {ep!r} is not a tcp/HOST:PORT endpoint"
        host, port = m.group(1), int(m.group(2))
        key = (name, port) if host in ("0.0.0.0", "[::]") else (host, port)
        assert key in self.ports, f"{name}: nothing in the compose file listens on {ep} ({sorted(self.ports)})"
        return f"tcp/127.0.0.1:{self.ports[key]}"

    def command(self, name: str, channel: str) -> list[str]:
        svc = self.services[name]
        mounts = {v.split(":")[1]: self.root / v.split(":")[0] for v in svc.get("volumes") or []}
        out = []
        for a in _command(svc, self.env):
            if _ENDPOINT.fullmatch(a):
                a = self.endpoint(name, a)
            for target, folder in mounts.items():
                if a == target or a.startswith(target + "/"):
                    a = str(folder) + a[len(target):]
            out.append(a)
        if "--duration" in out:
            out = _replace_option(out, "--duration", str(RUN_S))
        if "--connect-timeout" in out:
            out = _replace_option(out, "--connect-timeout", "60")
        if _option(out, "--transport") == "can":
            # No can0 here: the same frames over python-can's udp_multicast bus, a group of our own.
            out = _replace_option(out, "--can-interface", "udp_multicast")
            out = _replace_option(out, "--can-channel", channel)
        return out


def _run_pair(tr: _Translator, sim: str, ctl: str, channel: str) -> tuple[list[str], list[str], Path, Path]:
    sim_cmd, ctl_cmd = tr.command(sim, channel), tr.command(ctl, channel)
    env = dict(os.environ)
    env.update({k: str(v) for k, v in (tr.services[sim].get("environment") or {}).items()})
    sim_out, ctl_out = Path(_option(sim_cmd, "--out") or ""), Path(_option(ctl_cmd, "--out") or "")
    assert str(sim_out).startswith(str(tr.root)) and str(ctl_out).startswith(str(tr.root)), (sim_cmd, ctl_cmd)
    exe = _ultraslow_exe()
    pipes: dict[str, Any] = {
        "cwd": tr.root, "env": env, "stdout": subprocess.PIPE, "stderr": subprocess.STDOUT, "text": True
    }
    sim_p = subprocess.Popen([*exe, *sim_cmd[1:]], **pipes)
    try:
        ctl_p = subprocess.Popen([*exe, *ctl_cmd[1:]], **pipes)
        try:
            ctl_log, _ = ctl_p.communicate(timeout=120)
            sim_log, _ = sim_p.communicate(timeout=60)
        finally:
            ctl_p.kill()
    finally:
        sim_p.kill()
    assert sim_p.returncode == 0, f"{sim_cmd}\n{sim_log}"
    assert ctl_p.returncode == 0, f"{ctl_cmd}\n{ctl_log}"
    return sim_cmd, ctl_cmd, sim_out, ctl_out


def _check_logs(sim_out: Path, ctl_out: Path) -> None:
    truth = [t for topic, t, _ in read_messages(sim_out / "truth.mcap") if topic == "/sim/truth"]
    assert len(truth) >= 0.95 * RUN_S * 500, len(truth)
    assert truth[-1] - truth[0] >= RUN_S - 0.01
    assert sum(1 for topic, _, _ in read_messages(ctl_out / "run.mcap") if topic == "/lowcmd") >= 0.5 * RUN_S * 500
    summary = json.loads((sim_out / "sim_summary.json").read_text())
    assert summary["stop_reason"] == "duration", summary
    assert json.loads((ctl_out / "controller_summary.json").read_text())["ticks"] > 0


def test_compose_sim_and_controller_run_and_end(tmp_path: Path) -> None:
    """`up sim controller`: the controller dials the simulator; both end on their own."""
    services = _compose()["services"]
    tr = _Translator(services, ["sim", "controller"], tmp_path)
    _, ctl_cmd, sim_out, ctl_out = _run_pair(tr, "sim", "controller", "unused")
    assert _option(ctl_cmd, "--endpoint") == tr.endpoint("sim", "tcp/0.0.0.0:7447")
    assert sim_out == ctl_out == tmp_path / "runs" / "compose"
    _check_logs(sim_out, ctl_out)


def test_compose_sim_and_controller_run_through_the_router(tmp_path: Path) -> None:
    services = _compose()["services"]
    tr = _Translator(services, ["sim", "controller"], tmp_path, ROUTER_ENV)
    conf = zenoh.Config.from_file(str(ROUTER_CONFIG))
    router_port = tr.listen("zenoh-router", int(json.loads(conf.get_json("listen/endpoints"))[0].rsplit(":", 1)[1]))
    conf.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{router_port}"]))
    connect = [tr.endpoint("zenoh-router", e) for e in json.loads(conf.get_json("connect/endpoints"))]
    conf.insert_json5("connect/endpoints", json.dumps(connect))
    router = zenoh.open(conf)  # opened first, as compose starts it first: it must keep retrying the sim
    peers_seen: set[str] = set()
    done = threading.Event()

    def watch() -> None:
        while not done.is_set():
            peers_seen.update(str(z) for z in router.info.peers_zid())
            time.sleep(0.1)

    watcher = threading.Thread(target=watch, daemon=True)
    watcher.start()
    try:
        _, ctl_cmd, sim_out, ctl_out = _run_pair(tr, "sim", "controller", "unused")
    finally:
        done.set()
        watcher.join(timeout=5)
        router.close()
    assert _option(ctl_cmd, "--endpoint") == f"tcp/127.0.0.1:{router_port}"  # the controller dialled the router
    assert len(peers_seen) >= 2, f"router saw {len(peers_seen)} peers; expected the simulator and the controller"
    assert sim_out == ctl_out == tmp_path / "runs" / "compose"
    _check_logs(sim_out, ctl_out)


def test_compose_can_profile_command_lines_run(tmp_path: Path) -> None:
    services = _compose()["services"]
    assert services["sim-can"]["network_mode"] == "host" == services["controller-can"]["network_mode"]
    for name in ("sim-can", "controller-can"):
        cmd = _command(services[name])
        assert _option(cmd, "--transport") == "can" and _option(cmd, "--can-interface") == "socketcan"
        assert _option(cmd, "--can-channel") == "can0"
    tr = _Translator(services, ["sim-can", "controller-can"], tmp_path)
    channel = "239.74.163." + str(2 + (os.getpid() + 97) % 250)
    _, _, sim_out, ctl_out = _run_pair(tr, "sim-can", "controller-can", channel)
    _check_logs(sim_out, ctl_out)


def _collect_then_train(tmp_path: Path, short: bool) -> None:
    services = _compose()["services"]
    tr = _Translator(services, ["collect", "trainer"], tmp_path)
    collect = tr.command("collect", "unused")
    collect = _replace_option(collect, "--duration", "3" if short else "6")
    collect += ["--segment", "3", "--set", "gait.settle_s=2.0", "--no-plots"]
    exe = _ultraslow_exe()
    res = subprocess.run([*exe, *collect[1:], "--json"], cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-2000:]
    folder = Path(_option(collect, "--out") or "")
    assert (folder / "run.mcap").is_file()
    train = tr.command("trainer", "unused")
    assert Path(train[2]) == folder, (train, folder)  # the trainer reads what collect wrote
    if short:
        # `train` takes the folder (no "no such file"): a config error is the first thing it meets.
        bad = [*exe, *train[1:], "--set", "pretrain_epochs=-1"]
        res = subprocess.run(bad, cwd=tmp_path, capture_output=True, text=True, timeout=300)
        assert res.returncode == 2 and "pretrain_epochs" in res.stderr, res.stderr[-2000:]
        assert "no such file" not in res.stderr and "holds no run.mcap" not in res.stderr
        return
    small = ["--set", "pretrain_epochs=40", "--set", "patience=10", "--set", "admm_epochs=2", "--set", "max_iter=2",
             "--set", "min_iter=2", "--set", "n_verify=500", "--set", "val_fraction=0.2"]
    res = subprocess.run([*exe, *train[1:], *small], cwd=tmp_path, capture_output=True, text=True, timeout=1800)
    assert res.returncode in (0, 1), res.stdout[-2000:] + res.stderr[-2000:]
    out = Path(_option(train, "--out") or "")
    assert (out / "lfrh.npz").is_file(), sorted(p.name for p in out.iterdir())


@pytest.mark.timeout(900)
def test_compose_collect_writes_what_the_trainer_reads(tmp_path: Path) -> None:
    _collect_then_train(tmp_path, short=True)


@pytest.mark.slow
@pytest.mark.timeout(3600)
def test_compose_collect_then_train(tmp_path: Path) -> None:
    _collect_then_train(tmp_path, short=False)


@pytest.mark.slow
@pytest.mark.timeout(3600)
def test_offline_install_from_a_wheel_folder(tmp_path: Path) -> None:
    """The Dockerfile's install steps, run against a wheel folder with every index switched off (as
    `docker build --build-arg OFFLINE=1 --build-context wheels=DIR` does): a fresh venv gets the
    runtime dependencies from the folder, then the project without build isolation."""
    wheels = Path(os.environ.get("ULTRASLOW_WHEELS", ""))
    if not wheels.is_dir():
        pytest.skip("set ULTRASLOW_WHEELS to a folder filled by docker/fetch-wheels.sh")
    venv = tmp_path / "v"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=120)
    pip = [str(venv / "bin" / "python"), "-m", "pip"]
    env = dict(os.environ, PIP_NO_INDEX="1", PIP_FIND_LINKS=str(wheels), PIP_CONFIG_FILE=os.devnull)
    req = tmp_path / "requirements.txt"
    req.write_text(subprocess.run([sys.executable, str(DOCKER / "requirements.py"), str(REPO / "pyproject.toml")],
                                  capture_output=True, text=True, check=True).stdout)
    src = tmp_path / "src"  # what the image copies (a build leaves build/ behind: not in the checkout)
    shutil.copytree(REPO, src, ignore=shutil.ignore_patterns(".venv", "runs", ".git", "build", "*.egg-info",
                                                               "__pycache__", "tests", "docker", "docs"))
    steps = [
        [*pip, "install", "-q", "-c", str(REPO / "constraints.txt"), "-r", str(req), "setuptools>=68"],
        [*pip, "install", "-q", "-c", str(REPO / "constraints.txt"), "--no-deps", "--no-build-isolation", str(src)],
    ]
    for step in steps:
        res = subprocess.run(step, env=env, capture_output=True, text=True, timeout=1200, cwd=tmp_path)
        assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-2000:]
    res = subprocess.run([str(venv / "bin" / "ultraslow"), "scenarios"], capture_output=True, text=True, timeout=120,
                         cwd=tmp_path)
    assert res.returncode == 0 and "balance" in res.stdout, res.stderr
