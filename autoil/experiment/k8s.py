"""A grid's cells as a Kubernetes Indexed Job against a running fleet (``--k8s``).

``autoil experiment GRID --out DIR --k8s --connect tls/router:7447 [--jobs J]`` writes, and runs
nothing:

* ``DIR/k8s/configmap.json``: ConfigMap ``autoil-grid-<name>``, one key ``cell-<i>.toml`` per
  cell (its whole config);
* ``DIR/k8s/job.json``: Job ``autoil-grid-<name>``, ``completionMode: Indexed``, one completion
  per cell, ``parallelism`` J; pod i runs ``autoil run /etc/autoil/grid/cell-<i>.toml --out
  /var/lib/autoil/grid/cells/k<i> --resume --connect EP --fleet-secrets /etc/autoil/zenoh``
  (``--resume``: a restarted pod continues its cell after the last finished stage; on a fresh
  directory it starts). The conductor is the operator and starts the cell's actors and reset
  services, so the pod mounts the reset and operator client configs (secrets
  ``autoil-zenoh-reset``, ``-operator``, as deploy/README.md makes them), each local cell's own
  identity (``autoil-zenoh-actor-cell-K``) and the operator bundle's ``checkpoint-signing.pub``;
  run directories go to the PersistentVolumeClaim
  ``autoil-grid-runs`` (yours to provide, ReadWriteMany when J > 1);
* ``DIR/experiment.json`` with ``layout = "k8s"`` (cell i's run: ``DIR/cells/k<i>``) and
  ``sharing = false`` (the cells use the fleet's store).

Then ``kubectl -n autoil apply -f DIR/k8s/``; when the Job completes, copy the claim's
``cells/`` into ``DIR/cells/`` and ``autoil experiment report DIR`` writes the tables.
"""

from __future__ import annotations

import dataclasses
import json
from importlib.metadata import version
from pathlib import Path
from typing import Any

from autoil.experiment.grid import Grid, dump_toml
from autoil.recipe.config import RecipeConfig

IMAGE = f"autoil:{version('autoil')}"
"""The image the Job runs by default: the one deploy/README.md builds (``docker build -f
deploy/Dockerfile -t autoil:0.1.0 .``), tagged with this package's version, never an untagged
``autoil`` (which a cluster resolves to ``autoil:latest``); ``autoil experiment --image``."""
GRID_DIR, RUNS_DIR, SECRETS_DIR = "/etc/autoil/grid", "/var/lib/autoil/grid", "/etc/autoil/zenoh"
CLAIM = "autoil-grid-runs"
ROLE_ITEMS = {
    "reset": ("client-reset.json5",),
    "operator": ("client-operator.json5", "ca.pem", "checkpoint-signing.pub"),
}
"""What the conductor's pod mounts from each role's secret (ca.pem once); and from each of its
local cells' own (``actor-cell-K``, K < the grid's most ``recipe.actors``): that cell's
identity, ``client-actor-cell-K.json5`` (there is no shared actor credential)."""


def cell_items(grid: Grid) -> dict[str, tuple[str, ...]]:
    """The cell identities the grid's conductors start cells under: ``actor-cell-K``."""
    default = next(f.default for f in dataclasses.fields(RecipeConfig) if f.name == "actors")
    most = max(int(c.data.get("recipe", {}).get("actors", default)) for c in grid.cells)
    return {f"actor-cell-{k}": (f"client-actor-cell-{k}.json5",) for k in range(most)}


def run_dir(index: int) -> str:
    """Cell ``index``'s run directory, relative to the experiment directory."""
    return f"cells/k{index}"


def resources(grid: Grid, endpoint: str, jobs: int, image: str = IMAGE) -> list[dict[str, Any]]:
    """The ConfigMap and the Job of ``grid`` (plain dicts, as YAML would load them)."""
    name = f"autoil-grid-{grid.name}".lower().replace("_", "-")[:52]
    labels = {"app.kubernetes.io/part-of": "autoil", "autoil/grid": name}
    config_map = {
        "apiVersion": "v1",
        "kind": "ConfigMap",
        "metadata": {"name": name, "labels": labels},
        "data": {f"cell-{c.index}.toml": dump_toml(c.data) for c in grid.cells},
    }
    idx = "$(JOB_COMPLETION_INDEX)"
    args = [
        "run",
        f"{GRID_DIR}/cell-{idx}.toml",
        "--out",
        f"{RUNS_DIR}/cells/k{idx}",
        "--resume",
        "--connect",
        endpoint,
        "--fleet-secrets",
        SECRETS_DIR,
    ]
    secrets = [
        {
            "secret": {
                "name": f"autoil-zenoh-{role}",
                "items": [{"key": k, "path": k} for k in items],
            }
        }
        for role, items in {**ROLE_ITEMS, **cell_items(grid)}.items()
    ]
    container = {
        "name": "cell",
        "image": image,
        "args": args,
        "env": [
            {
                "name": "JOB_COMPLETION_INDEX",
                "valueFrom": {
                    "fieldRef": {
                        "fieldPath": (
                            "metadata.annotations['batch.kubernetes.io/job-completion-index']"
                        )
                    }
                },
            },
            {"name": "MUJOCO_GL", "value": "egl"},
        ],
        "resources": {"requests": {"cpu": "2", "memory": "4Gi"}, "limits": {"memory": "8Gi"}},
        "volumeMounts": [
            {"name": "grid", "mountPath": GRID_DIR, "readOnly": True},
            {"name": "zenoh", "mountPath": SECRETS_DIR, "readOnly": True},
            {"name": "runs", "mountPath": RUNS_DIR},
        ],
    }
    job = {
        "apiVersion": "batch/v1",
        "kind": "Job",
        "metadata": {"name": name, "labels": labels},
        "spec": {
            "completionMode": "Indexed",
            "completions": len(grid.cells),
            "parallelism": max(1, min(jobs, len(grid.cells))),
            "backoffLimit": 3 * len(grid.cells),
            "template": {
                "metadata": {"labels": labels},
                "spec": {
                    "restartPolicy": "OnFailure",
                    "securityContext": {"runAsUser": 10001, "fsGroup": 10001},
                    "containers": [container],
                    "volumes": [
                        {"name": "grid", "configMap": {"name": name}},
                        {"name": "zenoh", "projected": {"sources": secrets, "defaultMode": 0o440}},
                        {"name": "runs", "persistentVolumeClaim": {"claimName": CLAIM}},
                    ],
                },
            },
        },
    }
    return [config_map, job]


def write(grid: Grid, out: Path, endpoint: str, jobs: int, image: str = IMAGE) -> list[Path]:
    """``out/k8s/configmap.json`` and ``job.json`` (JSON, which kubectl reads as it reads YAML,
    without a YAML library at run time); their paths."""
    folder = Path(out) / "k8s"
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for doc, fname in zip(resources(grid, endpoint, jobs, image), ("configmap.json", "job.json")):
        path = folder / fname
        path.write_text(json.dumps(doc, indent=1) + "\n")
        paths.append(path)
    return paths
