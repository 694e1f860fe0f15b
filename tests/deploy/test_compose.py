"""docker-compose.yml against the launcher: same commands, five services, healthchecks, GPU override.

No Docker engine is needed: Compose's own parser (``docker-compose config``) validates and
normalizes the files when it is installed; otherwise PyYAML reads them (anchors and merge keys
included) and the checks run on that, without Compose's schema validation.
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess

import pytest
import yaml

from common.config import StackConfig, load_config
from lago.launcher import stack_commands
from services.inference.server import InferenceParams
from services.robot_sim.server import RobotSimParams
from tests.deploy import ROOT

SERVICES = ("router", "robot_sim", "inference", "planner", "refiner")
COMPOSE_CONFIG = "config/compose.yaml"


def _compose(*files: str) -> dict:
    """The resolved compose model: Compose's normalized output, or the YAML itself."""
    exe = shutil.which("docker-compose")
    if exe is None:
        model: dict = {}
        for f in files:
            # ${VAR:-default} and ${VAR-default} with nothing set in the environment -> default
            text = re.sub(r"\$\{[A-Za-z0-9_]+:?-([^}]*)\}", r"\1", (ROOT / f).read_text())
            # through JSON: YAML anchors share one object between services (a deep copy keeps the
            # sharing), and the merge must not edit one service's mapping through another's
            _merge(model, json.loads(json.dumps(yaml.safe_load(text))))
        return model
    args = [exe, "--project-directory", str(ROOT)]
    for f in files:
        args += ["-f", str(ROOT / f)]
    r = subprocess.run(
        [*args, "config"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
        env={"PATH": "/usr/bin:/bin", "HOME": "/tmp"},
    )  # no LAGO_*/TORCH_* from the caller
    assert r.returncode == 0, f"docker-compose config failed: {r.stderr}"
    return yaml.safe_load(r.stdout)


def _merge(into: dict, over: dict) -> None:
    """Compose's override rule for mappings: merge recursively, later files win."""
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(into.get(k), dict):
            _merge(into[k], v)
        else:
            into[k] = v


@pytest.fixture(scope="module")
def compose() -> dict:
    return _compose("docker-compose.yml")


def test_five_services_run_exactly_the_launcher_commands(compose):
    services = compose["services"]
    assert set(services) == set(SERVICES)
    cfg = load_config(ROOT / COMPOSE_CONFIG, env={})
    specs = {s.name: s for s in stack_commands(cfg, COMPOSE_CONFIG)}
    assert set(specs) == set(SERVICES)
    for name in SERVICES:
        assert services[name]["command"] == ["lago", *specs[name].argv], name
    assert specs["router"].argv == ["router", "--config", COMPOSE_CONFIG]


def test_healthchecks_restart_and_router_dependency(compose):
    for name, svc in compose["services"].items():
        assert svc["restart"] == "unless-stopped", name
        test = svc["healthcheck"]["test"]
        # the command tests/deploy/test_status.py runs against a live stack
        assert test == ["CMD", "lago", "status", "--service", name, "--config", COMPOSE_CONFIG], name
        if name == "router":
            continue
        assert svc["depends_on"]["router"]["condition"] == "service_healthy", name
        assert svc["environment"]["LAGO_CONFIG"] == COMPOSE_CONFIG
    (port,) = compose["services"]["router"]["ports"]
    # published on the host's loopback only: plain TCP without authentication commands the robot
    if isinstance(port, dict):  # Compose v2's long form
        assert port["host_ip"] == "127.0.0.1" and port["target"] == 7447, port
    else:
        assert re.fullmatch(r"127\.0\.0\.1:7447:7447(/tcp)?", str(port)), port


def test_compose_stack_file_wires_services_to_the_router_container():
    cfg = load_config(ROOT / COMPOSE_CONFIG, env={})
    assert cfg.router.listen == ["tcp/0.0.0.0:7447"]
    assert cfg.zenoh.connect == ["tcp/router:7447"] and cfg.zenoh.mode == "client"
    assert not cfg.zenoh.multicast_scouting
    assert set(cfg.services) == set(SERVICES) - {"router"}
    RobotSimParams(**cfg.service("robot_sim").params)
    InferenceParams(**cfg.service("inference").params)


def test_environment_keys_are_stack_config_keys(compose):
    # a LAGO_* variable that is not a stack key makes load_config refuse the whole config
    models = {"robot_sim": RobotSimParams, "inference": InferenceParams}
    for svc in compose["services"].values():
        for key in svc.get("environment") or {}:
            if not key.startswith("LAGO_") or key == "LAGO_CONFIG":
                continue
            path = [p.lower() for p in key[len("LAGO_") :].split("__")]
            assert path[0] in StackConfig.model_fields, key
            if path[0] == "services" and len(path) == 4 and path[2] == "params" and path[1] in models:
                assert path[3] in models[path[1]].model_fields, key
    for f in ("docker-compose.yml", "docker-compose.gpu.yml", "docker-compose.mtls.yml"):
        for var in re.findall(r"\$\{([A-Za-z0-9_]+)", (ROOT / f).read_text()):
            if var.startswith("LAGO_"):
                assert var[len("LAGO_") :].split("__")[0].lower() in StackConfig.model_fields, (f, var)


def test_gpu_reservation_only_in_the_override(compose):
    assert "deploy" not in compose["services"]["inference"], "a GPU reservation fails on CPU-only hosts"
    merged = _compose("docker-compose.yml", "docker-compose.gpu.yml")
    inf = merged["services"]["inference"]
    dev = inf["deploy"]["resources"]["reservations"]["devices"]
    assert dev == [{"driver": "nvidia", "count": 1, "capabilities": ["gpu"]}]
    assert inf["environment"]["LAGO_SERVICES__INFERENCE__PARAMS__DEVICE"] == "cuda"
    assert inf["command"] == compose["services"]["inference"]["command"]
    assert "deploy" not in merged["services"]["robot_sim"]


def test_dockerfile_and_dockerignore():
    text = (ROOT / "docker" / "Dockerfile").read_text()
    # the public base by default, a local one through the build argument
    assert re.search(r"^ARG BASE_IMAGE=python:3\.11-slim$", text, re.M)
    assert re.search(r"^FROM \$\{BASE_IMAGE\}$", text, re.M)
    assert re.search(r"^USER lago$", text, re.M)
    assert 'ARG TORCH_SPEC="torch==2.13.0"' in text
    assert re.search(r'^ARG TORCH_INDEX="https://download\.pytorch\.org/whl/cpu"', text, re.M)
    # torch from the chosen index first, then every other dependency from the lock, then the
    # package without resolving (so nothing replaces the chosen torch build)
    assert re.search(r"^RUN pip install -r requirements\.lock$", text, re.M)
    assert re.search(r"^RUN pip install --no-deps \. && pip check$", text, re.M)
    assert (
        text.index('"${TORCH_SPEC}"')
        < text.index("RUN pip install -r requirements.lock")
        < text.index("RUN pip install --no-deps .")
    )
    ignored = (ROOT / ".dockerignore").read_text().split()
    for entry in (".venv", "certs", "*.pem", "data", "runs", ".git"):
        assert entry in ignored, entry


MTLS_CONFIG = "config/compose_mtls.yaml"


def test_mtls_layout_every_link_tls_and_inference_apart():
    merged = _compose("docker-compose.yml", "docker-compose.mtls.yml")
    services = merged["services"]
    cfg = load_config(ROOT / MTLS_CONFIG, env={})
    specs = {s.name: s for s in stack_commands(cfg, MTLS_CONFIG)}
    assert cfg.router.listen == ["tls/0.0.0.0:7447"], "the router must not listen for plain TCP"
    assert cfg.router.config_file == "config/zenoh/router_mtls.json5"
    assert cfg.zenoh.connect == ["tls/router:7447"] and cfg.zenoh.tls.enable_mtls
    for name in SERVICES:
        svc = services[name]
        assert svc["command"] == ["lago", *specs[name].argv], name
        assert svc["healthcheck"]["test"] == ["CMD", "lago", "status", "--service", name, "--config", MTLS_CONFIG]
        assert svc["environment"]["LAGO_CONFIG"] == MTLS_CONFIG, name
        assert any(str(v).endswith(":/app/certs:ro") for v in _volumes(svc)), name
        if name != "router":  # each service presents its own certificate
            env = svc["environment"]
            assert env["LAGO_ZENOH__TLS__CONNECT_CERTIFICATE"] == f"certs/client-{name}.pem", name
            assert env["LAGO_ZENOH__TLS__CONNECT_PRIVATE_KEY"] == f"certs/client-{name}-key.pem", name
    assert set(_networks(services["inference"])) == {"gpu"}
    assert set(_networks(services["router"])) == {"default", "gpu"}
    for name in ("robot_sim", "planner", "refiner"):
        assert set(_networks(services[name])) <= {"default"}, name


def _networks(svc: dict) -> list[str]:
    nets = svc.get("networks") or ["default"]
    return list(nets)


def _volumes(svc: dict) -> list[str]:
    # Compose's normalized form is a string (v1) or a mapping (v2); the YAML fallback keeps strings
    out = []
    for v in svc.get("volumes", []):
        out.append(v if isinstance(v, str) else f"{v['source']}:{v['target']}{':ro' if v.get('read_only') else ''}")
    return out
