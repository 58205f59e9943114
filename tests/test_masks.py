"""The mask: resolution from layouts, offline/online equality, and bad configuration."""

from pathlib import Path

import gymnasium as gym
import mujoco
import numpy as np
import pytest

import pomdp_envs
from conftest import BASE_TASKS, HOPPER_FULL_DIM, rollout, stack
from pomdp_envs import PRESETS, ObservationMask
from pomdp_envs.tasks import DM_CONTROL, MUJOCO

OFFLINE_CHECKED_MASKS = [*PRESETS, "random:2", "keep:0-1", "drop:0"]


@pytest.mark.parametrize("task", BASE_TASKS)
def test_offline_mask_equals_the_masked_env_on_real_rollouts(task, make):
    """Record full states from the F env, mask them as a dataset would, compare bytes."""
    n_steps = 60
    full = stack(rollout(make(pomdp_envs.env_id(task, "F")), seed=7, n_steps=n_steps))
    for spec in OFFLINE_CHECKED_MASKS:
        env = make(pomdp_envs.env_id(task), mask=spec)
        mask = env.get_wrapper_attr("observation_mask")
        online = stack(rollout(env, seed=7, n_steps=n_steps))
        offline = mask.apply(full)
        if isinstance(online, dict):
            assert online.keys() == offline.keys()
            for key in online:
                assert online[key].dtype == offline[key].dtype
                assert online[key].tobytes() == offline[key].tobytes(), (spec, key)
        else:
            assert online.dtype == offline.dtype
            assert online.tobytes() == offline.tobytes(), spec


#: Contact and force readings: they respond to a velocity through the contacts (a sliding foot's friction)
#: but do not restate it, so D2 keeps them; only these kept groups may move when the root's velocity does.
FORCE_GROUPS = {"cfrc_ext", "qfrc_constraint", "touch", "force_torque", "imu"}
#: The tasks (docs/envs.md) whose root has a single linear dof or none: D2 drops their first two velocity dims.
NO_PLANAR_ROOT = {"InvertedPendulum", "InvertedDoublePendulum", "cartpole-swingup", "reacher-easy", "finger-spin"}


class Simulator:
    """A base task's simulator state in, its full flat observation out, read without the package's layouts:
    MuJoCo's ``_get_obs``, the maze's own ``_get_obs``, or dm_control's observation dict flattened in the
    Dict space's (sorted) key order."""

    def __init__(self, task):
        self.task = task
        self.env, self.layout = pomdp_envs.make_base_env(task)
        family = pomdp_envs.BASE_TASKS[task].family
        self.dm = self.env.unwrapped._env if family == DM_CONTROL else None
        unwrapped = self.env.unwrapped
        self.inner = getattr(unwrapped, "point_env", None) or getattr(unwrapped, "ant_env", None)
        self.inner = self.inner.unwrapped if self.inner is not None else None
        self.env.reset(seed=0)
        self.env.action_space.seed(0)

    @property
    def model(self):
        return self.dm.physics.model.ptr if self.dm else (self.inner or self.env.unwrapped).model

    def state(self):
        data = self.dm.physics.data if self.dm else (self.inner or self.env.unwrapped).data
        return np.array(data.qpos), np.array(data.qvel)

    def observe(self, qpos, qvel) -> np.ndarray:
        if self.dm:
            physics = self.dm.physics
            with physics.reset_context():
                physics.data.qpos[:], physics.data.qvel[:] = qpos, qvel
            obs = self.dm.task.get_observation(physics)
            return np.concatenate([np.asarray(obs[k], dtype=np.float64).ravel() for k in sorted(obs)])
        sim = self.inner or self.env.unwrapped
        sim.set_state(qpos, qvel)
        mujoco.mj_rnePostConstraint(sim.model, sim.data)  # cfrc_ext, as Gymnasium's step computes it
        if self.inner is None:
            return sim._get_obs()
        inner_obs = sim._get_obs()
        inner_obs = inner_obs[0] if isinstance(inner_obs, tuple) else inner_obs  # PointEnv adds an info dict
        return self.env.unwrapped._get_obs(inner_obs)["observation"]

    def root_velocity_directions(self, qpos) -> list[np.ndarray]:
        """The qvel changes that move the root along its two D2 axes at unit speed: dofs 0 and 1, except for
        quadruped, whose torso_velocity is the torso frame's x and y (its free joint's qvel is in world axes)."""
        nv = self.model.nv
        if self.task == "quadruped-run":
            self.observe(qpos, np.zeros(nv))
            axes = self.dm.physics.named.data.xmat["torso"].reshape(3, 3)
            return [np.concatenate([axes[:, k], np.zeros(nv - 3)]) for k in (0, 1)]
        return [np.eye(nv)[0], np.eye(nv)[1]]

    def walk(self, n_steps):
        """Random actions, stopping early where the episode ends (a fallen pendulum's velocities clip)."""
        for _ in range(n_steps):
            _, _, terminated, truncated, _ = self.env.step(self.env.action_space.sample())
            if terminated or truncated:
                return

    def close(self):
        self.env.close()


@pytest.mark.parametrize("task", BASE_TASKS)
def test_d2_drops_exactly_the_root_linear_velocities_and_no_kept_dim_restates_them(task):
    """Set one root translational velocity at a time in the simulator and find it in the observation: D2
    drops each dim that holds it, and no kept dim anywhere equals it or moves with it (contact forces aside)."""
    sim = Simulator(task)
    try:
        model = sim.model
        dropped = ObservationMask.resolve("D2", sim.layout).dropped
        kept = ObservationMask.resolve("D2", sim.layout).kept
        names = sim.layout.dim_names()
        if task not in NO_PLANAR_ROOT:  # the two dofs translate the root body (free or slide joints)
            for dof in (0, 1):
                joint = model.dof_jntid[dof]
                assert model.jnt_type[joint] in (0, 2)
                assert model.jnt_bodyid[joint] == model.body_rootid[model.jnt_bodyid[joint]]
        qpos, _ = sim.state()
        if task == "quadruped-run":
            qpos[3:7] = (1, 0, 0, 0)  # upright: the torso frame is the world's
        holders = set()
        for direction in sim.root_velocity_directions(qpos):
            speed = 0.6180
            obs = sim.observe(qpos, speed * direction)
            holding = {i for i in range(len(obs)) if np.isclose(obs[i], speed, rtol=0, atol=1e-9)}
            assert holding and holding <= set(dropped), [names[i] for i in holding]
            near = [names[i] for i in kept if np.isclose(abs(obs[i]), speed, rtol=1e-3, atol=1e-4)]
            assert not near, f"kept dims restate the root velocity: {near}"
            holders |= holding
        assert holders == set(dropped)  # D2 drops nothing that does not hold one of the two

        sim.walk(30)  # mid-episode, in contact: perturbing the root's velocity moves only what D2 drops
        qpos, qvel = sim.state()
        for k, direction in enumerate(sim.root_velocity_directions(qpos)):
            before, after = sim.observe(qpos, qvel), sim.observe(qpos, qvel + 0.25 * direction)
            moved = {names[i] for i in kept if not np.isclose(after[i], before[i], rtol=0, atol=1e-9)}
            assert {name.split("[")[0] for name in moved} <= FORCE_GROUPS, sorted(moved)
            first = sim.layout.velocity[k]
            assert after[first] - before[first] == pytest.approx(0.25)
    finally:
        sim.close()


DM_TASKS = [t for t, b in pomdp_envs.BASE_TASKS.items() if b.family == DM_CONTROL]
#: dm_control keys that are neither positions nor velocities: kept by F and D2 only (docs/envs.md, "Masks").
SENSOR_KEYS = {"touch", "force_torque", "imu", "egocentric_state.act"}


def _readme_task_table() -> dict[str, tuple[int, int, int]]:
    """(dims, kept by P, kept by V) of each base task, as docs/envs.md's table of ids states them."""
    rows = {}
    for line in (Path(__file__).resolve().parent.parent / "docs" / "envs.md").read_text().splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 7 and cells[0] in pomdp_envs.BASE_TASKS:
            rows[cells[0]] = (int(cells[3]), int(cells[4]), int(cells[5]))
    return rows


def _suite_groups(task) -> dict[str, tuple[int, ...]]:
    """Each key's flat indices, derived from dm_control's own observation dict (in the suite's order, not
    sorted) and Gymnasium's rule that a Dict space sorts its keys; quadruped's egocentric_state cut by the
    model's hinge count and actuator state, in the order dm_control stacks them."""
    sim = Simulator(task)
    try:
        physics = sim.dm.physics
        sizes = {key: np.asarray(value).size for key, value in sim.dm.task.get_observation(physics).items()}
        splits = {}
        if task == "quadruped-run":
            hinges = int((physics.model.jnt_type == mujoco.mjtJoint.mjJNT_HINGE).sum())
            splits["egocentric_state"] = {"hinge_qpos": hinges, "hinge_qvel": hinges, "act": int(physics.model.na)}
    finally:
        sim.close()
    groups, start = {}, 0
    for key in sorted(sizes):
        parts = {f"{key}.{part}": n for part, n in splits[key].items()} if key in splits else {key: sizes[key]}
        assert sum(parts.values()) == sizes[key]
        for name, size in parts.items():
            groups[name] = tuple(range(start, start + size))
            start += size
    return groups


@pytest.mark.parametrize("task", DM_TASKS)
def test_dm_control_layout_and_key_masks_match_the_suite_observation_dict(task, make):
    groups = _suite_groups(task)
    _, layout = pomdp_envs.make_base_env(task)
    assert list(layout.group_names) == list(groups)  # key order
    assert dict(layout.groups) == groups  # and sizes
    env = make(pomdp_envs.env_id(task, "F"))
    flat, _ = env.reset(seed=3)
    dm = env.unwrapped._env
    suite = {k: np.asarray(v, dtype=np.float64).ravel() for k, v in dm.task.get_observation(dm.physics).items()}
    if task == "quadruped-run":  # the split holds what dm_control stacks: hinge angles, their velocities, act
        named = dm.physics.named.data
        hinge_names = [dm.physics.model.id2name(j, "joint") for j in
                       np.flatnonzero(dm.physics.model.jnt_type == mujoco.mjtJoint.mjJNT_HINGE)]
        parts = {"hinge_qpos": named.qpos[hinge_names], "hinge_qvel": named.qvel[hinge_names],
                 "act": dm.physics.data.act}
        suite.update({f"egocentric_state.{k}": np.asarray(v, dtype=np.float64) for k, v in parts.items()})
        np.testing.assert_allclose(np.concatenate(list(parts.values())), suite.pop("egocentric_state"), atol=1e-6)
    np.testing.assert_allclose(flat, np.concatenate([suite[k] for k in groups]), rtol=1e-6, atol=1e-6)
    for key in groups:  # keep:<key> gives the suite's value of that key; drop:<key> all the others, in order
        kept, _ = make(pomdp_envs.env_id(task), mask=f"keep:{key}").reset(seed=3)
        np.testing.assert_allclose(kept, suite[key], rtol=1e-6, atol=1e-6)
        if len(groups) > 1:
            dropped, _ = make(pomdp_envs.env_id(task), mask=f"drop:{key}").reset(seed=3)
            others = np.concatenate([suite[k] for k in groups if k != key])
            np.testing.assert_allclose(dropped, others, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("task", DM_TASKS)
def test_dm_control_p_and_v_partition_the_kinematic_keys_with_the_readme_counts(task):
    groups = _suite_groups(task)
    kinematic = {i for key, idx in groups.items() if key not in SENSOR_KEYS for i in idx}
    sim = Simulator(task)
    try:
        p = set(ObservationMask.resolve("P", sim.layout).kept)
        v = set(ObservationMask.resolve("V", sim.layout).kept)
        assert not p & v and p | v == kinematic
        assert (sim.layout.size, len(p), len(v)) == _readme_task_table()[task]
        sim.walk(5)  # and by what they hold: velocities move with qvel, positions do not
        qpos, qvel = sim.state()
        before = sim.observe(qpos, qvel)
        after = sim.observe(qpos, qvel + np.random.default_rng(0).uniform(0.5, 1.0, sim.model.nv))
        moved = {i for i in range(len(before)) if not np.isclose(before[i], after[i], rtol=0, atol=1e-9)}
        assert v <= moved and not p & moved
    finally:
        sim.close()


@pytest.mark.parametrize("task", [t for t, b in pomdp_envs.BASE_TASKS.items() if b.family == MUJOCO])
def test_position_and_velocity_presets_partition_the_joint_state(task):
    """Read from the simulator, not the layout: V is one dim per qvel dof, each moving with qvel and not with qpos;
    P's dims move with qpos alone. Other dims (Ant's and Humanoid's cinert, cvel, contact forces) are in neither."""
    sim = Simulator(task)
    try:
        p = set(ObservationMask.resolve("P", sim.layout).kept)
        v = set(ObservationMask.resolve("V", sim.layout).kept)
        assert p and v and not p & v
        sim.walk(5)
        qpos, _ = sim.state()
        rng = np.random.default_rng(0)
        qvel = rng.uniform(-1.0, 1.0, sim.model.nv)  # well inside Walker2d's velocity clip of 10
        before = sim.observe(qpos, qvel)
        by_qvel = sim.observe(qpos, qvel + rng.uniform(0.5, 1.0, sim.model.nv))
        by_qpos = sim.observe(qpos + rng.uniform(0.05, 0.1, sim.model.nq), qvel)

        def moved(after):
            return {i for i in range(len(before)) if not np.isclose(before[i], after[i], rtol=0, atol=1e-9)}
        assert len(v) == sim.model.nv and v <= moved(by_qvel) and not v & moved(by_qpos)
        assert p <= moved(by_qpos) and not p & moved(by_qvel)
    finally:
        sim.close()


def test_mask_forms_resolve_as_documented():
    _, layout = pomdp_envs.make_base_env("Hopper")
    assert ObservationMask.resolve("keep:0-2,7", layout).kept == (0, 1, 2, 7)
    assert ObservationMask.resolve("drop:qvel", layout).kept == layout.position
    assert ObservationMask.resolve("keep:qvel", layout).kept == layout.velocity
    a = ObservationMask.resolve("random:4", layout, seed=3)
    assert len(a.dropped) == 4
    assert a == ObservationMask.resolve("random:4", layout, seed=3)
    others = {ObservationMask.resolve("random:4", layout, seed=s).dropped for s in range(10)}
    assert len(others) > 1


def test_random_mask_is_fixed_by_mask_seed_through_gym_make(make):
    masks = [make("pomdp_envs/Hopper-v0", mask="random:3", mask_seed=s).get_wrapper_attr("observation_mask")
             for s in (5, 5, 6)]
    assert masks[0] == masks[1]
    assert masks[0].dropped != masks[2].dropped
    for mask in ("D2", "drop:0", None):  # a seed that would pick nothing is refused rather than ignored
        with pytest.raises(ValueError, match=r"mask_seed=1 picks the dims of 'random:<K>' only"):
            make("pomdp_envs/Hopper-v0", mask=mask, mask_seed=1)
    with pytest.raises(ValueError, match="unknown mask 'radnom:3'"):  # a typo is named as one, seed or not
        make("pomdp_envs/Hopper-v0", mask="radnom:3", mask_seed=1)
    for seed in (-1, "3", 1.5):  # numpy's SeedSequence error, a dozen frames deep, never named mask_seed
        with pytest.raises(ValueError, match="mask_seed must be an int >= 0"):
            make("pomdp_envs/Hopper-v0", mask="random:3", mask_seed=seed)


def test_mask_round_trips_through_json_dict():
    mask = pomdp_envs.get_mask("pomdp_envs/AntMaze_UMaze-D2-v0")
    assert ObservationMask.from_dict(mask.to_dict()) == mask
    assert mask.key == "observation"


def test_apply_rejects_states_of_the_wrong_size():
    mask = pomdp_envs.get_mask("pomdp_envs/Hopper-D2-v0")
    with pytest.raises(ValueError, match=f"{mask.size} dims"):
        mask.apply(np.zeros((4, 17)))
    with pytest.raises(ValueError, match="dict observation with key 'observation'"):
        pomdp_envs.get_mask("pomdp_envs/PointMaze_UMaze-D2-v0").apply(np.zeros(4))


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"mask": "D3"}, r"unknown mask 'D3'.*F, P, V, D2"),
        ({"mask": f"keep:0,{HOPPER_FULL_DIM}"}, rf"out of range: valid indices are 0\.\.{HOPPER_FULL_DIM - 1}"),
        ({"mask": "keep:height"}, r"groups are \['qpos', 'qvel'\]"),
        ({"mask": f"drop:0-{HOPPER_FULL_DIM - 1}"}, r"keeps no dims"),
        ({"mask": f"random:{HOPPER_FULL_DIM}"}, rf"0 <= K < {HOPPER_FULL_DIM}"),
        ({"flicker_prob": 1.5}, r"flicker_prob must be a probability in \[0, 1\]"),
        ({"dropout_prob": -0.1}, r"dropout_prob must be a probability in \[0, 1\]"),
        ({"dropout_prob": float("nan")}, r"dropout_prob must be a probability"),
        ({"noise_std": -1.0}, r"noise_std must be a finite number >= 0"),
        ({"task": "Hopperr"}, r"unknown base task 'Hopperr'.*'Hopper'"),
        ({"mask": "drop:5-"}, r"cannot read mask item '5-'"),
        ({"mask": "keep:4-0"}, r"mask range '4-0' runs backwards: write it low-high, '0-4'"),
        ({"mask": "keep: 5 - 2"}, r"mask range '5 - 2' runs backwards: write it low-high, '2-5'"),
        ({"dropout_prob": None}, r"dropout_prob must be a number; got None"),
        ({"flicker_prob": "often"}, r"flicker_prob must be a number; got 'often'"),
    ],
)
def test_bad_configuration_fails_at_make_time(kwargs, message):
    with pytest.raises(ValueError, match=message):
        gym.make("pomdp_envs/Hopper-v0", **kwargs)


def test_a_presets_id_refuses_another_mask_and_a_number_given_as_text_is_read():
    with pytest.raises(ValueError, match=r"Hopper-D2-v0 fixes the mask D2; for mask='P'.*pomdp_envs/Hopper-v0"):
        gym.make("pomdp_envs/Hopper-D2-v0", mask="P")
    env = gym.make("pomdp_envs/Hopper-D2-v0", flicker_prob="0.5")
    assert env.get_wrapper_attr("observation_mask").spec == "D2"
    assert env.get_wrapper_attr("corruption").flicker_prob == 0.5


def test_the_demo_applies_a_mask_override_to_the_tasks_configurable_id(capsys):
    """Its default id, Hopper-D2-v0, fixes its mask: ``--mask P`` shows Hopper-v0 under P, not an error."""
    from pomdp_envs import demo

    demo.main(["--mask", "P", "--steps", "1"])
    p = ObservationMask.resolve("P", pomdp_envs.make_base_env("Hopper")[1])
    out = capsys.readouterr().out
    assert out.startswith(f"pomdp_envs/Hopper-v0: base task Hopper, mask 'P', the agent sees {len(p.kept)} of {p.size}")
