"""The absolute-pose action space (actors.sim.action_space) and 6-D rotations
(policies.action_repr): a scripted demonstration moves an absolute cell exactly as a delta one,
episodes carry their space, one training set holds one space, a cell refuses a policy of the other
space, and a Diffusion Policy with 6-D rotations trains, samples cell actions and round-trips a
checkpoint."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from actors.collect import cell_config_json
from actors.demonstrators import DemoConfig
from actors.policies import ScriptedPolicy
from actors.sim.robosuite_cell import RobosuiteCell, SimCellConfig
from bus.messages import PolicySpec, TensorSpec
from episodes.meta_record import episode_action_space
from episodes.synthetic import synthetic_episode
from learner.dataset import WindowDataset
from policies.action_repr import ActionRepr, matrix_to_rotvec, rotvec_to_matrix
from policies.checkpoint import SpecMismatch, check_spec


def _demo(space: str, steps: int) -> tuple[np.ndarray, np.ndarray, bool]:
    cell = RobosuiteCell(SimCellConfig(task="Lift", action_space=space, seed=3))
    try:
        cell.reset(seed=7)
        policy = ScriptedPolicy("Lift", DemoConfig(seed=5), cell.privileged, cell.from_delta)
        policy.reseed(11)
        policy.reset()
        states, actions = [], []
        for _ in range(steps):
            action = policy.predict_action([cell.get_obs()])[0]
            cell.exec_actions(action[None], np.zeros(1, dtype=np.int64))
            states.append(cell.sim_state())
            actions.append(action)
        return np.array(states), np.array(actions), cell.env_success()
    finally:
        cell.close()


def test_a_scripted_demo_moves_an_absolute_cell_as_a_delta_one():
    delta_states, delta_actions, delta_ok = _demo("delta", 120)
    abs_states, abs_actions, abs_ok = _demo("absolute", 120)
    # the same motion (float rounding only; reading the pose one substep stale gave 1.1 here)
    assert np.abs(delta_states - abs_states).max() < 1e-6
    assert delta_ok and abs_ok
    # ... from other actions: absolute targets in the base frame, not the deltas passed through
    assert np.abs(abs_actions[:, :6] - delta_actions[:, :6]).min(axis=0).max() > 0.1
    assert np.abs(abs_actions[:, 3:6]).max() > 1.5  # a top-down grasp: rotation angle near pi
    assert np.abs(abs_actions[:, 6] - delta_actions[:, 6]).max() == 0.0  # the gripper as it was


def test_deltas_through_an_absolute_cell_hold_the_arm_where_a_raw_zero_would_not():
    cell = RobosuiteCell(SimCellConfig(task="Lift", action_space="absolute", seed=1))
    try:
        cell.reset(seed=2)
        start = cell.privileged()["eef_pos"].copy()
        for _ in range(5):  # what reset skills play: deltas, converted by the cell
            cell.env.step(cell.from_delta(np.zeros(cell.action_dim)))
        assert np.linalg.norm(cell.privileged()["eef_pos"] - start) < 0.01
        for _ in range(5):  # a zero *absolute* target is the robot base
            cell.env.step(np.zeros(cell.action_dim))
        assert np.linalg.norm(cell.privileged()["eef_pos"] - start) > 0.05
    finally:
        cell.close()


def test_the_space_is_recorded_and_one_training_set_holds_one():
    absolute = SimCellConfig(task="Lift", action_space="absolute")
    assert episode_action_space({"cell_config": cell_config_json(absolute)}) == "absolute"
    assert episode_action_space({"cell_config": cell_config_json(SimCellConfig())}) == "delta"
    assert episode_action_space({}) == "delta"  # episodes without a cell config: older ones
    with pytest.raises(ValueError, match="action space"):
        episode_action_space({"cell_config": json.dumps({"action_space": "joint"})})
    with pytest.raises(ValueError, match="action space"):
        SimCellConfig(action_space="velocity")

    def episode(i: int, space: str):
        ep = synthetic_episode(f"ep-{i}", 40, seed=i)
        extra = {"cell_config": cell_config_json(SimCellConfig(action_space=space))}
        return dataclasses.replace(ep, meta=dataclasses.replace(ep.meta, extra=extra))

    keys = ["robot0_eef_pos"]
    spec = WindowDataset([episode(0, "absolute"), episode(1, "absolute")], keys).spec()
    assert spec.action_space == "absolute"
    assert WindowDataset([episode(0, "delta")], keys).spec().action_space == "delta"
    with pytest.raises(
        ValueError, match="two action spaces.*ep-0 \\(delta\\).*ep-1 \\(absolute\\)"
    ):
        WindowDataset([episode(0, "delta"), episode(1, "absolute")], keys)


def test_a_cell_refuses_a_policy_of_the_other_space():
    from actors.checkpoints import _spec_problem
    from bus.messages import CheckpointAnnouncement

    obs = {"robot0_eef_pos": TensorSpec((3,), "float32")}
    cell_obs = {"robot0_eef_pos": ((3,), "float32")}
    absolute = PolicySpec(obs=obs, action_dim=7, action_space="absolute")
    check_spec(absolute, cell_obs, 7, "absolute")
    with pytest.raises(SpecMismatch, match="absolute actions, the cell takes delta"):
        check_spec(absolute, cell_obs, 7, "delta")
    with pytest.raises(SpecMismatch, match="delta actions, the cell takes absolute"):
        check_spec(PolicySpec(obs=obs, action_dim=7), cell_obs, 7, "absolute")
    ann = CheckpointAnnouncement(
        policy="p", version="p-1", sha256="0" * 64, size_bytes=1, spec=absolute
    )
    assert "absolute actions" in _spec_problem(ann, cell_obs, 7, "delta")
    assert _spec_problem(ann, cell_obs, 7, "absolute") == ""


def test_rotations_round_trip_and_6d_is_continuous_where_axis_angle_flips():
    rotvecs = np.concatenate(
        [
            Rotation.random(500, random_state=0).as_rotvec(),
            [[0, 0, 0], [1e-9, 0, 0], [np.pi, 0, 0], [0, 0, -np.pi + 1e-6]],
        ]
    )
    mats = rotvec_to_matrix(torch.tensor(rotvecs)).numpy()
    assert np.abs(mats - Rotation.from_rotvec(rotvecs).as_matrix()).max() < 1e-12
    back = matrix_to_rotvec(torch.tensor(mats)).numpy()
    assert np.abs(Rotation.from_rotvec(back).as_matrix() - mats).max() < 1e-12
    assert np.linalg.norm(back, axis=1).max() <= np.pi + 1e-12

    repr6 = ActionRepr("rotation_6d", 7)
    assert repr6.dim == 10 and ActionRepr("axis_angle", 7).dim == 7
    # two axis-angle vectors of nearly the same pose on either side of the pi flip
    a = np.array([0.5, 0.0, 0.1, 0.0, 0.0, np.pi - 1e-3, 1.0])
    b = a.copy()
    b[3:6] = [0.0, 0.0, -np.pi + 1e-3]
    ea, eb = (repr6.encode(torch.tensor(x)).numpy() for x in (a, b))
    assert np.abs(a[3:6] - b[3:6]).max() > 6.0  # axis-angle: far apart
    assert np.abs(ea - eb).max() < 3e-3  # 6-D: close
    for x, e in ((a, ea), (b, eb)):
        out = repr6.decode(torch.tensor(e)).numpy()
        assert np.abs(out[[0, 1, 2, 6]] - x[[0, 1, 2, 6]]).max() == 0.0
        assert (
            np.abs(
                Rotation.from_rotvec(out[3:6]).as_matrix()
                - Rotation.from_rotvec(x[3:6]).as_matrix()
            ).max()
            < 1e-9
        )
    with pytest.raises(ValueError, match="action_rotation"):
        ActionRepr("quaternion", 7)
    with pytest.raises(ValueError, match=">= 6 dims"):
        ActionRepr("rotation_6d", 4)


@pytest.mark.parametrize("algorithm", ["diffusion", "idql"])
def test_a_6d_diffusion_policy_trains_samples_cell_actions_and_round_trips(tmp_path, algorithm):
    from learner.train import build_policy, load_experiment, train
    from policies.checkpoint import load_checkpoint
    from policies.diffusion.policy import DiffusionConfig
    from policies.idql.policy import IDQLConfig

    def episode(i: int):
        ep = synthetic_episode(f"ep-{i}", 40, seed=i)
        acts = ep.steps.actions.copy()
        acts[:, :3] = np.random.default_rng(i).normal(0.5, 0.05, (40, 3))
        acts[:, 3:6] = Rotation.from_euler(
            "x", (np.pi - 0.05 + 0.1 * np.arange(40) / 40)[:, None]
        ).as_rotvec()
        extra = {"cell_config": cell_config_json(SimCellConfig(action_space="absolute"))}
        return dataclasses.replace(
            ep,
            meta=dataclasses.replace(ep.meta, extra=extra),
            steps=dataclasses.replace(ep.steps, actions=acts),
        )

    keys = ("robot0_eef_pos", "robot0_gripper_qpos")
    dataset = WindowDataset(
        [episode(i) for i in range(3)], keys, horizon=8, n_obs_steps=2, n_action_steps=4
    )
    kwargs = dict(
        obs_keys=keys,
        down_dims=(16, 32),
        diffusion_step_embed_dim=16,
        horizon=8,
        n_action_steps=4,
        num_inference_steps=4,
        action_rotation="rotation_6d",
    )
    policy_cfg = (
        DiffusionConfig(**kwargs)
        if algorithm == "diffusion"
        else IDQLConfig(**kwargs, critic_hidden=(16, 16), num_samples=2)
    )
    cfg = load_experiment(
        {"train": {"steps": 3, "batch_size": 8, "num_threads": 1, "lr_warmup_steps": 1}}
    )
    cfg = dataclasses.replace(cfg, policy=policy_cfg)
    policy, _ = build_policy(cfg, dataset)
    assert policy.model.final_conv[-1].out_channels == 10  # the U-Net models 6-D rotations
    # the normaliser was fitted on encoded actions: 6-D entries of rotation matrices
    stats = policy.normalizer.stats("action")
    encoded = policy.action_repr.encode_np(dataset.actions)
    assert stats["min"].shape == (10,)
    assert np.allclose(stats["min"].numpy(), encoded.min(0))
    assert np.allclose(stats["max"].numpy(), encoded.max(0))
    if algorithm == "idql":  # the critic scores chunks in the actor's representation
        assert policy.critic_action(torch.zeros(2, 4, 7)).shape == (2, 4 * 10)
    result = train(cfg, dataset, tmp_path, progress=False)
    loaded, meta = load_checkpoint(
        tmp_path / "checkpoints" / f"{result.checkpoint.version}.safetensors"
    )
    assert meta.spec.action_space == "absolute" and loaded.config.action_rotation == "rotation_6d"
    obs = {k: torch.zeros(1, 2, *dataset.obs[k].shape[1:]) for k in keys}
    out = loaded.predict_action(obs, torch.Generator().manual_seed(0))
    assert out.shape == (1, 4, 7)  # cell actions: position, axis-angle, gripper
    assert float(out[..., 3:6].norm(dim=-1).max()) <= np.pi + 1e-5
