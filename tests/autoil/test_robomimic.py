"""robomimic export/import: real scripted Lift episodes -> store root -> HDF5 -> new store root."""

from __future__ import annotations

import dataclasses
import json
import shutil
import time
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pytest

from actors import demo
from actors.sim.robosuite_cell import SimCellConfig
from autoil.commands.episodes_cmd import main as episodes_main
from autoil.formats.robomimic_io import (
    RobomimicFileError,
    cell_config_from_env_args,
    env_args,
    sorted_demo_names,
)
from bus.messages import Tag
from episodes.format import Episode, read_episode, write_episode
from episodes.store_client import fetch_episode, list_episodes
from replay_store.config import Layout
from replay_store.index import Index
from replay_store.rebuild import TagLog
from tests.replay_store.conftest import store_factory  # noqa: F401  (a fixture: a real store)

CAMERA = "agentview"


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[Episode]]:
    """A store root with 2 real Lift episodes (one camera): the 2nd relabelled autonomous, the
    1st tagged success."""
    tmp = tmp_path_factory.mktemp("robomimic")
    out = tmp / "demos"
    assert (
        demo.main(
            [
                "--env",
                "Lift",
                "--episodes",
                "2",
                "--out",
                str(out),
                "--max-steps",
                "30",
                "--cameras",
                CAMERA,
                "--image-size",
                "24",
                "32",
            ]
        )
        == 0
    )
    root = tmp / "store"
    layout = Layout(root)
    episodes = [read_episode(p) for p in sorted(out.glob("*.mcap"))]
    episodes[1] = dataclasses.replace(
        episodes[1], meta=dataclasses.replace(episodes[1].meta, source="autonomous", round=2)
    )
    for ep in episodes:
        write_episode(layout.episode(ep.meta.task, ep.meta.episode_id), ep)
    tag = Tag(episode_id=episodes[0].meta.episode_id, label="success", score=1.0, detector="env")
    layout.make_dirs()
    TagLog(layout.tags_log).append(tag, time.time_ns())
    assert episodes_main(["reindex", "--root", str(root)]) == 0
    return root, episodes


def export(root: Path, out: Path, *filters: str) -> int:
    return episodes_main(
        ["export", "--root", str(root), "--format", "robomimic", "--out", str(out), *filters]
    )


def import_(path: Path, root: Path, *flags: str) -> int:
    return episodes_main(
        ["import", "--format", "robomimic", str(path), "--root", str(root), *flags]
    )


def imported(root: Path) -> dict[str, Episode]:
    """origin episode id -> imported episode."""
    eps = [read_episode(p) for p in sorted((root / "episodes" / "Lift").glob("*.mcap"))]
    return {ep.meta.extra["origin_episode_id"]: ep for ep in eps}


@pytest.fixture(scope="module")
def exported(store: tuple[Path, list[Episode]], tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("export") / "lift.hdf5"
    assert export(store[0], out) == 0
    return out


def test_export_layout(store: tuple[Path, list[Episode]], exported: Path) -> None:
    _, episodes = store
    with h5py.File(exported, "r") as f:
        data = f["data"]
        assert sorted(data) == ["demo_0", "demo_1"]
        assert data.attrs["total"] == sum(ep.meta.n_steps for ep in episodes)
        env = json.loads(data.attrs["env_args"])
        assert env["env_name"] == "Lift" and env["type"] == 1
        kw = env["env_kwargs"]
        assert kw["robots"] == ["Panda"] and kw["control_freq"] == 20.0
        assert kw["camera_names"] == [CAMERA]
        assert (kw["camera_heights"], kw["camera_widths"]) == (24, 32)
        assert kw["controller_configs"]["body_parts"]["right"]["type"] == "OSC_POSE"
        for i, ep in enumerate(episodes):
            g, n = data[f"demo_{i}"], ep.meta.n_steps
            assert g.attrs["num_samples"] == n
            assert g.attrs["model_file"] == ep.initial_state.model_xml
            assert g.attrs["autoil_episode_id"] == ep.meta.episode_id
            assert (g.attrs["source"], g.attrs["round"]) == (ep.meta.source, ep.meta.round)
            np.testing.assert_array_equal(g["states"][()], ep.steps.states)
            np.testing.assert_array_equal(g["actions"][()], ep.steps.actions)
            assert sorted(g["obs"]) == sorted(ep.steps.obs)
            for key, arr in ep.steps.obs.items():
                assert g[f"obs/{key}"].dtype == arr.dtype
                np.testing.assert_array_equal(g[f"obs/{key}"][()], arr)
            image = g[f"obs/{CAMERA}_image"]
            assert image.dtype == np.uint8 and image.shape == (n, 24, 32, 3)
            assert g["dones"][()].tolist() == [0] * (n - 1) + [1]
            last = float(bool(ep.meta.env_success))
            assert g["rewards"][()].tolist() == [0.0] * (n - 1) + [last]
        assert f["mask/human"][()].tolist() == [b"demo_0"]
        assert f["mask/autonomous"][()].tolist() == [b"demo_1"]


def test_export_filters(store: tuple[Path, list[Episode]], tmp_path: Path) -> None:
    root, episodes = store
    for flags, want in (
        (["--label", "success"], 0),
        (["--source", "autonomous"], 1),
        (["--round", "2", "--task", "Lift"], 1),
    ):
        out = tmp_path / "f.hdf5"
        assert export(root, out, *flags) == 0
        with h5py.File(out, "r") as f:
            assert list(f["data"]) == ["demo_0"]
            assert f["data/demo_0"].attrs["autoil_episode_id"] == episodes[want].meta.episode_id
    assert export(root, tmp_path / "none.hdf5", "--task", "Stack") == 2
    assert not list(tmp_path.glob("none.hdf5*"))


def test_import_round_trip(
    store: tuple[Path, list[Episode]], exported: Path, tmp_path: Path
) -> None:
    _, episodes = store
    root = tmp_path / "new"
    assert import_(exported, root) == 0
    got = imported(root)
    assert set(got) == {ep.meta.episode_id for ep in episodes}
    for ep in episodes:
        new = got[ep.meta.episode_id]
        m = new.meta
        assert (m.source, m.seed, m.round, m.policy_version) == ("human", None, 0, "none")
        assert m.env_success == ep.meta.env_success and m.operator_s == ep.meta.operator_s
        assert m.extra["obs_from"] == "file" and m.episode_id != ep.meta.episode_id
        np.testing.assert_array_equal(new.steps.actions, ep.steps.actions)
        np.testing.assert_array_equal(new.steps.states, ep.steps.states)
        assert sorted(new.steps.obs) == sorted(ep.steps.obs)
        for key, arr in ep.steps.obs.items():
            assert new.steps.obs[key].dtype == arr.dtype
            np.testing.assert_array_equal(new.steps.obs[key], arr)
        assert new.initial_state.model_xml == ep.initial_state.model_xml
        np.testing.assert_array_equal(new.initial_state.flat_state, ep.initial_state.flat_state)
    with Index(Layout(root).index_path) as index:
        assert index.episode_ids() == {ep.meta.episode_id for ep in got.values()}
    assert episodes_main(["verify", "--root", str(root)]) == 0


def _as_raw_robosuite(path: Path) -> None:
    """Turn an export into robosuite's raw ``demo.hdf5`` form: env/env_info, states, actions,
    model_file; no obs, rewards, dones or autoil attrs."""
    with h5py.File(path, "a") as f:
        data = f["data"]
        env = json.loads(data.attrs["env_args"])
        for key in list(data.attrs):
            del data.attrs[key]
        data.attrs["env"] = env["env_name"]
        data.attrs["env_info"] = json.dumps(env["env_kwargs"])
        for g in data.values():
            for key in ("obs", "rewards", "dones"):
                del g[key]
            for key in list(g.attrs):
                if key != "model_file":
                    del g.attrs[key]
        del f["mask"]


def test_import_without_obs_rederives_them(
    store: tuple[Path, list[Episode]], exported: Path, tmp_path: Path
) -> None:
    _, episodes = store
    raw = tmp_path / "demo.hdf5"
    shutil.copy(exported, raw)
    _as_raw_robosuite(raw)
    root = tmp_path / "new"
    assert import_(raw, root) == 0
    eps = sorted(
        (read_episode(p) for p in (root / "episodes" / "Lift").glob("*.mcap")),
        key=lambda e: e.meta.extra["robomimic_demo"],
    )
    assert len(eps) == len(episodes)
    for new, ep in zip(eps, episodes):
        assert new.meta.extra["obs_from"] == "replay" and new.meta.operator_s == 0.0
        assert new.meta.env_success == ep.meta.env_success
        assert sorted(new.steps.obs) == sorted(ep.steps.obs)
        for key, arr in ep.steps.obs.items():
            assert new.steps.obs[key].dtype == arr.dtype, key
            np.testing.assert_allclose(new.steps.obs[key], arr, rtol=0, atol=1e-6, err_msg=key)


def _fresh_root_untouched(
    path: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], message: str
) -> None:
    root = tmp_path / "never"
    capsys.readouterr()
    assert import_(path, root) == 2
    assert message in capsys.readouterr().err
    assert not root.exists()


def test_bad_input_writes_nothing(
    exported: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    junk = tmp_path / "junk.hdf5"
    junk.write_bytes(b"this is not HDF5\n" * 10)
    _fresh_root_untouched(junk, tmp_path, capsys, "not a readable HDF5 file")
    empty = tmp_path / "empty.hdf5"
    with h5py.File(empty, "w") as f:
        f.create_group("something_else")
    _fresh_root_untouched(empty, tmp_path, capsys, "no 'data' group")
    bad = tmp_path / "bad.hdf5"  # demo_0 fine, demo_1 has a NaN action: nothing may be imported
    shutil.copy(exported, bad)
    with h5py.File(bad, "a") as f:
        actions = f["data/demo_1/actions"][()]
        actions[3, 2] = np.nan
        f["data/demo_1/actions"][...] = actions
    _fresh_root_untouched(bad, tmp_path, capsys, "data/demo_1/actions: non-finite")
    with h5py.File(bad, "a") as f:
        del f["data/demo_1/states"]
    _fresh_root_untouched(bad, tmp_path, capsys, "data/demo_1: no dataset 'states'")


def test_import_to_running_store(
    store: tuple[Path, list[Episode]],
    exported: Path,
    store_factory: Any,
) -> None:
    _, episodes = store
    running = store_factory()
    endpoint = f"tcp/127.0.0.1:{running.port}"
    assert (
        episodes_main(
            [
                "import",
                "--format",
                "robomimic",
                str(exported),
                "--no-sim",
                "--connect",
                endpoint,
                "--fleet",
                f"t{running.port}",
            ]
        )
        == 0
    )
    rows = list_episodes(running.client)
    assert len(rows) == len(episodes) and {r.source for r in rows} == {"human"}
    assert sorted(r.n_steps for r in rows) == sorted(ep.meta.n_steps for ep in episodes)
    by_origin = {}
    for row in rows:
        ep = fetch_episode(running.client, row.episode_id)
        by_origin[ep.meta.extra["origin_episode_id"]] = ep
    for ep in episodes:  # --no-sim: success from rewards[-1], which the export derived from it
        assert by_origin[ep.meta.episode_id].meta.env_success == bool(ep.meta.env_success)


def test_env_args_of_older_robomimic_files() -> None:
    """robomimic v0.1-era env_args (robosuite 1.2 part controller config) map to a cell config."""
    meta = {
        "env_name": "PickPlaceCan",
        "type": 1,
        "env_kwargs": {
            "robots": ["Panda"],
            "controller_configs": {"type": "OSC_POSE", "kp": 150},
            "control_freq": 20,
            "use_camera_obs": True,
            "camera_names": ["agentview", "robot0_eye_in_hand"],
            "camera_heights": 84,
            "camera_widths": 84,
        },
    }
    cfg = cell_config_from_env_args(meta)
    got = (cfg.task, cfg.robot, cfg.controller, cfg.control_hz)
    assert got == ("PickPlaceCan", "Panda", "OSC_POSE", 20.0)
    assert cfg.cameras == ("agentview", "robot0_eye_in_hand") and cfg.camera_hw == (84, 84)
    assert cfg.action_space == "delta"
    meta["env_kwargs"]["use_camera_obs"] = False
    assert cell_config_from_env_args(meta, task="Lift").cameras == ()
    # absolute targets: robomimic's abs datasets (control_delta false), robosuite 1.5 input_type
    meta["env_kwargs"]["controller_configs"]["control_delta"] = False
    assert cell_config_from_env_args(meta).action_space == "absolute"
    new = env_args(SimCellConfig(task="Lift", action_space="absolute"))
    assert (
        new["env_kwargs"]["controller_configs"]["body_parts"]["right"]["input_type"] == "absolute"
    )
    assert cell_config_from_env_args(new).action_space == "absolute"
    assert sorted_demo_names(["demo_10", "demo_2", "demo_1"]) == ["demo_1", "demo_2", "demo_10"]
    with pytest.raises(RobomimicFileError):
        sorted_demo_names(["demo_1", "mask"])


def test_import_falls_back_to_states_when_replay_deviates(
    store: tuple[Path, list[Episode]], exported: Path, tmp_path: Path
) -> None:
    """A demo whose actions do not reproduce its states (as from another robosuite version):
    observations come from the recorded states (robomimic's way), exact at the initial state."""
    _, episodes = store
    raw = tmp_path / "drift.hdf5"
    shutil.copy(exported, raw)
    _as_raw_robosuite(raw)
    with h5py.File(raw, "a") as f:
        del f["data/demo_1"]
        f["data/demo_0/actions"][5:, 0] += 0.5  # the replay leaves the recorded states
    root = tmp_path / "new"
    assert import_(raw, root) == 0
    (new,) = [read_episode(p) for p in (root / "episodes" / "Lift").glob("*.mcap")]
    orig = episodes[0]
    assert new.meta.extra["obs_from"] == "states"
    np.testing.assert_array_equal(new.steps.states, orig.steps.states)
    for key, arr in orig.steps.obs.items():
        assert new.steps.obs[key].shape == arr.shape and new.steps.obs[key].dtype == arr.dtype
        np.testing.assert_array_equal(new.steps.obs[key][0], arr[0], err_msg=key)


def test_a_recipe_refuses_demos_in_another_action_space(exported: Path, tmp_path: Path) -> None:
    """recipe.human = "robomimic" with delta demos for cells that take absolute targets: refused
    before anything starts (the run used to train on them, then hang in eval-0)."""
    from autoil.recipe.conductor import Conductor
    from bus.errors import ConfigError
    from tests.recipe.test_run import TINY

    text = TINY.read_text()
    assert 'action_space = "absolute"' in text  # the tiny recipe's cells take absolute targets
    cfg = tmp_path / "c.toml"
    cfg.write_text(
        text.replace(
            'name = "tiny"', f'name = "tiny"\nhuman = "robomimic"\nhuman_file = "{exported}"', 1
        )
    )
    with pytest.raises(
        ConfigError, match="its demos act in delta actions, the recipe's cells take absolute ones"
    ):
        Conductor(cfg, tmp_path / "run")
    assert not (tmp_path / "run").exists()  # nothing written
    cfg.write_text(cfg.read_text().replace('action_space = "absolute"', 'action_space = "delta"'))
    Conductor(cfg, tmp_path / "run2")  # the same file for delta cells: accepted
