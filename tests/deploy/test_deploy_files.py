"""deploy/ is checked against the code: every service of the compose file, the Kubernetes
manifests and the systemd units runs a real ``autoil`` subcommand with flags its own argparse
parser accepts, its bus configuration resolves (with secrets made by
broker_cfg/make_fleet_secrets.py), images are the ones deploy/ builds, and ports match the
router's broker config. (No Docker daemon or cluster is needed: the files are parsed.)"""

from __future__ import annotations

import argparse
import importlib
import json
import re
import shlex
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
import yaml

from autoil.cli import COMMANDS
from broker_cfg.make_fleet_secrets import bundle_files
from bus.flags import resolve
from bus.session import zenoh_config
from tests.conftest import REPO

DEPLOY = REPO / "deploy"
ZENOH_DIR = "/etc/autoil/zenoh"
# Subcommands whose module dispatches to tools first; their service parser lives elsewhere.
SERVICE_PARSER = {"success": "success.service"}
ROLE_OF = {"router": "router", "status": "viewer", "operator": "operator", "estop": "operator"}
CELLS = ("cell-0", "cell-1", "cell-2", "cell-3")
"""The cells the secrets fixture makes identities for (make_fleet_secrets.py --cells 4): every
actor of the deploy files runs under its own cell's identity."""
IMAGES = {"autoil:0.1.0": "Dockerfile", "autoil-cuda:0.1.0": "Dockerfile.cuda"}


def _router_port() -> int:
    import zenoh

    zc = zenoh.Config.from_file(str(REPO / "broker_cfg" / "lan-secure-router.json5"))
    (endpoint,) = json.loads(zc.get_json("listen/endpoints"))
    return int(endpoint.rsplit(":", 1)[1])


@pytest.fixture(scope="module")
def secrets_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    if shutil.which("openssl") is None:
        pytest.skip("the openssl command is needed to make the fleet's secrets")
    out = tmp_path_factory.mktemp("secrets")
    subprocess.run(
        [
            sys.executable,
            str(REPO / "broker_cfg" / "make_fleet_secrets.py"),
            "--out",
            str(out),
            "--host",
            "router",
            "--cells",
            str(len(CELLS)),
            "--config-dir",
            ZENOH_DIR,
        ],
        check=True,
        capture_output=True,
    )
    return out


def _parser(command: str) -> argparse.ArgumentParser:
    modules = {name: module for name, module, _ in COMMANDS}
    assert command in modules, f"{command!r} is not an autoil subcommand ({sorted(modules)})"
    module = importlib.import_module(SERVICE_PARSER.get(command, modules[command]))
    return module.build_parser()


def check_autoil_argv(argv: list[str], secrets_dir: Path, where: str) -> argparse.Namespace:
    """``argv`` = [SUBCOMMAND, flags...]: parsed by that subcommand's parser, its files mapped
    into this checkout / the generated secrets, and its bus config resolved."""
    command, flags = argv[0], argv[1:]
    try:
        args = _parser(command).parse_args(flags)
    except SystemExit as exc:
        pytest.fail(f"{where}: autoil {shlex.join(argv)} is rejected by its parser ({exc})")
    role = ROLE_OF.get(command, command)
    if command == "actor":  # a cell runs under its own identity alone
        role = f"actor-{args.cell}"
    mapped = []
    for path in args.config:
        if path.startswith(ZENOH_DIR):  # what the role's own bundle (roles/ROLE/) holds
            name = Path(path).name
            want = "router.json5" if role == "router" else f"client-{role}.json5"
            assert name == want, f"{where}: autoil {command} uses {name}, expected {want}"
            local = secrets_dir / "roles" / role / name
            assert local.exists(), f"{where}: {name} is not in the {role} bundle"
            mapped.append(str(local))
        elif path.startswith(("/app/", "/opt/autoil/")):  # the image's / the hosts' checkout
            local = REPO / path.removeprefix("/app/").removeprefix("/opt/autoil/")
            assert local.exists(), f"{where}: {path} is not in the image ({local} missing)"
            mapped.append(str(local))
        else:
            pytest.fail(f"{where}: config {path} is neither in the image nor a fleet secret")
    args.config = mapped
    # key files named by --set come from the role's own bundle; a secure fleet signs checkpoints
    settings = dict(s.partition("=")[::2] for s in args.set)
    for value in settings.values():
        if value.strip('"').startswith(ZENOH_DIR):
            name = Path(value.strip('"')).name
            assert name in bundle_files(role), f"{where}: {name} is not in the {role} bundle"
    need = {
        "learner": "learner.signing_key",
        "actor": "actor.checkpoint_public_key",
        "store": "store.checkpoint_public_key",
    }.get(command)
    assert need is None or need in settings, f"{where}: autoil {command} without --set {need}"
    bus = resolve(args).bus
    assert bus.mode == ("router" if role == "router" else "client"), f"{where}: mode {bus.mode}"
    zenoh_config(bus)  # the Zenoh config builds
    return args


# --- compose ---------------------------------------------------------------------------------


def _compose() -> dict:
    return yaml.safe_load((DEPLOY / "compose.yaml").read_text())


def _compose_argv(name: str, svc: dict) -> list[str]:
    cmd = svc["command"]
    if svc.get("entrypoint") == ["/bin/sh", "-c"]:
        (script,) = cmd
        words = shlex.split(script.replace("$${HOSTNAME}", "0123456789ab"))
        assert words[:2] == ["exec", "autoil"], f"compose {name}: {script!r}"
        return words[2:]
    assert "entrypoint" not in svc, f"compose {name}: the image's entrypoint is autoil"
    return list(cmd)


def test_compose_services(secrets_dir: Path) -> None:
    services = _compose()["services"]
    assert {"router", "store", "success", "reset", "learner"} <= set(services)
    assert not any("actor" in name for name in services), "cells come from compose.cells.yaml"
    for name, svc in services.items():
        assert svc["image"] in IMAGES, f"compose {name}: image {svc['image']}"
        args = check_autoil_argv(_compose_argv(name, svc), secrets_dir, f"compose {name}")
        mounts = [v.split(":")[1] for v in svc.get("volumes", [])]
        assert ZENOH_DIR in mounts, f"compose {name}: no {ZENOH_DIR} mount"
        role = ROLE_OF.get(_compose_argv(name, svc)[0], _compose_argv(name, svc)[0])
        (source,) = [v.split(":")[0] for v in svc["volumes"] if v.split(":")[1] == ZENOH_DIR]
        assert source == f"./fleet-secrets/roles/{role}", f"compose {name} mounts {source}"
        if name == "store":
            assert any(args.root.startswith(m + "/") for m in mounts if m != ZENOH_DIR)
    assert services["learner"]["image"] == "autoil-cuda:0.1.0"
    assert services["learner"]["deploy"]["resources"]["reservations"]["devices"][0][
        "capabilities"
    ] == ["gpu"]
    # a CPU-only host runs the fleet too: one learner per profile, no GPU reserved by the CPU one
    # (one learner reserving a GPU made `up` fail on a host without one)
    cpu = services["learner-cpu"]
    assert services["learner"]["profiles"] == ["gpu"] and cpu["profiles"] == ["cpu"]
    assert cpu["image"] == "autoil:0.1.0" and "deploy" not in cpu
    by_profile = {n for n, svc in services.items() if {"cpu", "gpu"} & set(svc.get("profiles", []))}
    assert by_profile == {"learner", "learner-cpu"}  # the rest of the fleet starts with either
    assert services["router"]["ports"] == [f"{_router_port()}:{_router_port()}"]


def test_compose_cells_one_identity_each(secrets_dir: Path) -> None:
    """make_fleet_secrets.py's compose.cells.yaml: one actor service per cell, each running
    under its own cell's identity and mounting that bundle alone."""
    cells = yaml.safe_load((secrets_dir / "compose.cells.yaml").read_text())
    base = _compose()["services"]
    assert set(cells["services"]) == {f"actor-{c}" for c in CELLS}
    for name, svc in cells["services"].items():
        cell = name.removeprefix("actor-")
        assert svc["image"] in IMAGES and svc["depends_on"] == ["router"]
        args = check_autoil_argv(list(svc["command"]), secrets_dir, f"compose {name}")
        assert args.cell == cell
        (source,) = [v.rsplit(":", 2)[0] for v in svc["volumes"] if f":{ZENOH_DIR}:" in v]
        assert source == str((secrets_dir / "roles" / f"actor-{cell}").resolve()), source
        assert not set(cells["services"]) & set(base)
    assert set(cells["volumes"]) == {f"spool-{c}" for c in CELLS}


# --- Kubernetes -------------------------------------------------------------------------------


def _k8s_docs() -> list[dict]:
    docs = []
    for f in sorted((DEPLOY / "k8s").glob("*.yaml")):
        if f.name != "kustomization.yaml":
            docs += [d for d in yaml.safe_load_all(f.read_text()) if d]
    return docs


def test_kustomization_lists_every_manifest() -> None:
    kust = yaml.safe_load((DEPLOY / "k8s" / "kustomization.yaml").read_text())
    files = {f.name for f in (DEPLOY / "k8s").glob("*.yaml")} - {"kustomization.yaml"}
    assert set(kust["resources"]) == files
    assert {i["name"] for i in kust["images"]} == {t.split(":")[0] for t in IMAGES}
    assert {f"{i['newName']}:{i['newTag']}" for i in kust["images"]} == set(IMAGES)
    if shutil.which("kubectl"):  # renders offline; a server-side dry run needs a cluster
        res = subprocess.run(
            ["kubectl", "kustomize", str(DEPLOY / "k8s")], capture_output=True, text=True
        )
        assert res.returncode == 0, res.stderr
        kinds = sorted(d["kind"] for d in yaml.safe_load_all(res.stdout) if d)
        assert kinds == sorted(d["kind"] for d in _k8s_docs())


def _torchrun_gpus(container: dict) -> int:
    """``--nproc-per-node`` of a container whose command is ``torchrun ... -m autoil.cli``."""
    cmd = container["command"]
    assert cmd[:3] == ["torchrun", "--standalone", "--nproc-per-node"], cmd
    assert cmd[4:] == ["-m", "autoil.cli"], cmd  # then the args: an autoil command line
    return int(cmd[3])


def test_multigpu_overlay_runs_one_learner_process_per_gpu() -> None:
    """deploy/k8s-multigpu patches the learner to 4 torchrun processes and 4 GPUs, together."""
    kust = yaml.safe_load((DEPLOY / "k8s-multigpu" / "kustomization.yaml").read_text())
    assert kust["resources"] == ["../k8s"]
    (patch,) = kust["patches"]
    assert patch["target"] == {"kind": "Deployment", "name": "learner"}
    (learner,) = [
        d for d in _k8s_docs() if d["kind"] == "Deployment" and d["metadata"]["name"] == "learner"
    ]
    for op in yaml.safe_load(patch["patch"]):  # JSON-patch "replace" on the base manifest
        assert op["op"] == "replace"
        *parents, last = [p.replace("~1", "/") for p in op["path"].strip("/").split("/")]
        node = learner
        for p in parents:
            node = node[int(p)] if isinstance(node, list) else node[p]
        key = int(last) if isinstance(node, list) else last
        assert key in node if isinstance(node, dict) else key < len(node), op["path"]
        node[key] = op["value"]
    (c,) = learner["spec"]["template"]["spec"]["containers"]
    assert _torchrun_gpus(c) == c["resources"]["limits"]["nvidia.com/gpu"] == 4
    if shutil.which("kubectl"):
        res = subprocess.run(
            ["kubectl", "kustomize", str(DEPLOY / "k8s-multigpu")], capture_output=True, text=True
        )
        assert res.returncode == 0, res.stderr


def _cell_identity_files(w: dict, actor: dict, volumes: dict) -> set[str]:
    """What the cell StatefulSet's actor container sees in /etc/autoil/zenoh: the files its
    init container copies there from the cells' Secret, with the pod name as the cell (here
    cell-0). The actor container itself never mounts that Secret."""
    (init,) = w["spec"]["template"]["spec"]["initContainers"]
    assert volumes["cells"]["secret"]["secretName"] == "autoil-zenoh-cells"
    assert volumes["zenoh"]["emptyDir"]["medium"] == "Memory"
    assert {m["name"] for m in actor["volumeMounts"]} == {"spool", "zenoh"}, "cells Secret mounted"
    mounts = {m["name"]: m["mountPath"] for m in init["volumeMounts"]}
    assert mounts == {"cells": "/cells", "zenoh": "/zenoh"}
    (script,) = init["args"]
    script = script.replace("$(POD_NAME)", "cell-0")
    copied = re.search(r"cp (.*) /zenoh/", script)
    assert copied, script
    names = {
        Path(f.replace('"$f"', "/cells/client-actor-cell-0.json5")).name
        for f in copied.group(1).split()
    }
    assert "f=/cells/client-actor-cell-0.json5" in script and "exit 1" in script
    return names


def test_k8s_workloads(secrets_dir: Path) -> None:
    docs = _k8s_docs()
    workloads = {
        d["metadata"]["name"]: d for d in docs if d["kind"] in ("Deployment", "StatefulSet")
    }
    assert set(workloads) == {"router", "store", "success", "reset", "learner", "cell"}
    port = _router_port()
    for name, w in workloads.items():
        (c,) = w["spec"]["template"]["spec"]["containers"]
        assert c["image"] in ("autoil", "autoil-cuda"), f"k8s {name}: image {c['image']}"
        env = {e["name"] for e in c.get("env", [])}
        argv = [
            re.sub(r"\$\((\w+)\)", lambda m: "cell-0" if m.group(1) in env else m.group(0), a)  # noqa: B023
            for a in c["args"]
        ]
        assert not any("$(" in a for a in argv), f"k8s {name}: undefined variable in {argv}"
        args = check_autoil_argv(argv, secrets_dir, f"k8s {name}")
        volumes = {v["name"]: v for v in w["spec"]["template"]["spec"].get("volumes", [])}
        role = ROLE_OF.get(argv[0], argv[0])
        if argv[0] == "actor":  # the cells: the init container copies the pod's own identity
            role = f"actor-{args.cell}"
            secret_items = _cell_identity_files(w, c, volumes)
        else:
            secret_items = {i["path"] for i in volumes["zenoh"]["secret"]["items"]}
            assert volumes["zenoh"]["secret"]["secretName"] == f"autoil-zenoh-{role}", name
        assert secret_items <= set(bundle_files(role)), f"k8s {name}: {secret_items}"
        for path in args.config:
            if path.startswith(str(secrets_dir)):
                assert Path(path).name in secret_items, f"k8s {name}: {path} not mounted"
        for setting in args.set:  # key files named by --set are mounted too
            value = setting.partition("=")[2].strip('"')
            if value.startswith(ZENOH_DIR):
                assert Path(value).name in secret_items, f"k8s {name}: {value} not mounted"
        if "command" in c:  # the learner: torchrun, one process per GPU of the pod
            assert _torchrun_gpus(c) == c["resources"]["limits"]["nvidia.com/gpu"], name
        assert "ca.pem" in secret_items
    assert workloads["store"]["kind"] == "StatefulSet"
    claim = workloads["store"]["spec"]["volumeClaimTemplates"][0]["metadata"]["name"]
    (store_c,) = workloads["store"]["spec"]["template"]["spec"]["containers"]
    mount = next(m["mountPath"] for m in store_c["volumeMounts"] if m["name"] == claim)
    assert store_c["args"][store_c["args"].index("--root") + 1].startswith(mount + "/")
    (learner_c,) = workloads["learner"]["spec"]["template"]["spec"]["containers"]
    assert (
        learner_c["image"] == "autoil-cuda"
        and learner_c["resources"]["limits"]["nvidia.com/gpu"] == 1
    )
    assert workloads["cell"]["kind"] == "StatefulSet" and workloads["cell"]["spec"]["replicas"] >= 1
    (router_c,) = workloads["router"]["spec"]["template"]["spec"]["containers"]
    assert [p["containerPort"] for p in router_c["ports"]] == [port]
    services = [
        d for d in docs if d["kind"] == "Service" and d["spec"].get("selector") == {"app": "router"}
    ]
    assert services and all(p["port"] == port for s in services for p in s["spec"]["ports"])


# --- systemd, images, broker configs ----------------------------------------------------------


@pytest.mark.parametrize(
    "unit", sorted((DEPLOY / "systemd").glob("*.service")), ids=lambda p: p.name
)
def test_systemd_units(unit: Path, secrets_dir: Path) -> None:
    lines = unit.read_text().splitlines()
    (exec_start,) = [ln.split("=", 1)[1] for ln in lines if ln.startswith("ExecStart=")]
    words = shlex.split(
        exec_start.replace("%i", "cell-3").replace("$AUTOIL_ACTOR_ARGS", "--env=Lift")
    )
    assert words[0] == "/opt/autoil/.venv/bin/autoil", exec_start
    check_autoil_argv(words[1:], secrets_dir, unit.name)
    assert "[Install]" in lines and any(ln.startswith("Restart=") for ln in lines)


@pytest.mark.parametrize("name", sorted(IMAGES.values()))
def test_dockerfiles(name: str) -> None:
    text = (DEPLOY / name).read_text()
    meta = tomllib.loads((REPO / "pyproject.toml").read_text())
    for pattern in meta["tool"]["setuptools"]["packages"]["find"]["include"]:
        pkg = pattern.rstrip("*")
        assert f"COPY {pkg} ./{pkg}" in text, f"{name} does not copy package {pkg}"
    torch_pin = next(d for d in meta["project"]["dependencies"] if d.startswith("torch=="))
    assert f"pip install --index-url ${{TORCH_INDEX}} {torch_pin}" in text
    assert 'ENTRYPOINT ["autoil"]' in text
    # the LeRobot export and import run in the image: its extra is installed
    assert 'RUN pip install ".[lerobot]"' in text
    assert (DEPLOY / f"{name}.dockerignore").exists()
    if name == "Dockerfile":
        assert f"EXPOSE {_router_port()}" in text


def test_secure_client_template_points_at_router_port() -> None:
    text = (REPO / "broker_cfg" / "lan-secure-client.json5").read_text()
    assert f'"tls/ROUTER_HOST:{_router_port()}"' in text


# --- autoil experiment --k8s: a grid as an Indexed Job -----------------------------------------
def test_experiment_k8s_job_runs_each_cell_with_its_config_and_secrets(
    secrets_dir: Path, tmp_path: Path
) -> None:
    from autoil.commands.run_cmd import build_parser as run_parser
    from autoil.experiment import k8s
    from autoil.experiment.grid import load_grid
    from autoil.recipe import Conductor

    grid = load_grid(REPO / "tests" / "recipe" / "tiny_grid.toml")
    config_map, job = k8s.resources(grid, "tls/router:7447", jobs=2)
    spec = job["spec"]
    assert (spec["completionMode"], spec["completions"], spec["parallelism"]) == ("Indexed", 2, 2)
    pod = spec["template"]["spec"]
    (c,) = pod["containers"]
    assert c["image"] == "autoil:0.1.0" and c["image"] in IMAGES  # the documented build, tagged
    (index_env,) = [e for e in c["env"] if e["name"] == "JOB_COMPLETION_INDEX"]
    assert "job-completion-index" in index_env["valueFrom"]["fieldRef"]["fieldPath"]
    mounts = {m["name"]: m["mountPath"] for m in c["volumeMounts"]}
    volumes = {v["name"]: v for v in pod["volumes"]}
    assert volumes["grid"]["configMap"]["name"] == config_map["metadata"]["name"]
    assert volumes["runs"]["persistentVolumeClaim"]["claimName"] == k8s.CLAIM
    mounted: dict[str, Path] = {}  # what the pod sees in the secrets folder, from which bundle
    for source in volumes["zenoh"]["projected"]["sources"]:
        role = source["secret"]["name"].removeprefix("autoil-zenoh-")
        for item in source["secret"]["items"]:
            assert item["key"] in bundle_files(role), f"{item['key']} is not in the {role} bundle"
            assert item["path"] not in mounted, f"{item['path']} mounted twice"
            mounted[item["path"]] = secrets_dir / "roles" / role / item["key"]
    pod_secrets = tmp_path / "zenoh"
    pod_secrets.mkdir()
    for name, src in mounted.items():
        shutil.copy(src, pod_secrets / name)
    for i, cell in enumerate(grid.cells):
        argv = [a.replace("$(JOB_COMPLETION_INDEX)", str(i)) for a in c["args"]]
        args = run_parser().parse_args(argv[1:])
        assert argv[0] == "run" and args.resume and args.connect == ["tls/router:7447"]
        assert str(args.config).startswith(mounts["grid"] + "/")
        assert str(args.out) == f"{mounts['runs']}/{k8s.run_dir(i)}"
        text = config_map["data"][args.config.name]
        assert tomllib.loads(text) == cell.data
        assert str(args.fleet_secrets) == mounts["zenoh"]
        cfg = tmp_path / args.config.name
        cfg.write_text(text)
        # the conductor accepts the pod's files: its three roles' configs and the signing key
        cond = Conductor(
            cfg, tmp_path / f"run-{i}", connect=tuple(args.connect), secrets=pod_secrets
        )
        assert cond.public_key == (pod_secrets / "checkpoint-signing.pub").resolve()


def test_experiment_k8s_image_is_tagged_and_can_be_set(tmp_path: Path) -> None:
    """The Job's image is the documented build's tag by default (an untagged ``autoil`` pulls
    ``autoil:latest``), and ``autoil experiment --k8s --image`` sets it; ``--image`` without
    ``--k8s`` is a usage error."""
    from autoil.experiment import k8s, main
    from autoil.experiment.grid import load_grid

    grid = load_grid(REPO / "tests" / "recipe" / "tiny_grid.toml")
    image = "registry.example/autoil:0.1.0"
    _, job_path = k8s.write(grid, tmp_path, "tls/router:7447", 2, image)
    job = json.loads(job_path.read_text())
    assert job["spec"]["template"]["spec"]["containers"][0]["image"] == image
    grid_file = str(REPO / "tests" / "recipe" / "tiny_grid.toml")
    assert main([grid_file, "--out", str(tmp_path / "x"), "--image", image]) == 2
    assert not (tmp_path / "x").exists()


def test_the_wheel_ships_what_the_commands_read(tmp_path: Path) -> None:
    """The container installs the wheel, not the checkout: the LeRobot key map must be in it
    (the image could not run the LeRobot export: 'key map .../configs/lerobot/keymap.toml: No
    such file')."""
    import zipfile

    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "--no-deps",
            "--no-build-isolation",
            "-q",
            "-w",
            str(tmp_path),
            str(REPO),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert res.returncode == 0, res.stderr[-3000:]
    (wheel,) = tmp_path.glob("autoil-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    assert "autoil/formats/lerobot_keymap.toml" in names
    from autoil.formats.lerobot_map import DEFAULT_KEYMAP

    assert DEFAULT_KEYMAP.name == "lerobot_keymap.toml" and DEFAULT_KEYMAP.is_file()
