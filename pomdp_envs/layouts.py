"""Where each part of a base task's flat observation lives.

A layout names contiguous groups of a flat observation vector (``qpos``,
``qvel``, ``cfrc_ext`` for MuJoCo; one group per observation key for
dm_control) and says which dims are positions and which are velocities. Masks
are resolved against a layout, never against hard-coded indices.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass

from gymnasium import spaces


@dataclass(frozen=True)
class ObservationLayout:
    """Named index groups of a flat observation of ``size`` dims.

    ``key`` is set when the observation is a dict and only ``obs[key]`` is
    masked (the Gymnasium-Robotics mazes keep their goal keys untouched).
    ``root_velocity_copies`` are dims outside the velocity block that restate
    the root's two linear velocities (Humanoid's ``cvel``); D2 drops them too.
    """

    size: int
    groups: tuple[tuple[str, tuple[int, ...]], ...]
    position: tuple[int, ...]
    velocity: tuple[int, ...]
    key: str | None = None
    root_velocity_copies: tuple[int, ...] = ()

    def __post_init__(self):
        covered = sorted(i for _, idx in self.groups for i in idx)
        if covered != list(range(self.size)):
            raise ValueError(
                f"layout groups must tile range({self.size}) exactly; got {dict(self.groups)}"
            )

    @property
    def group_names(self) -> tuple[str, ...]:
        return tuple(name for name, _ in self.groups)

    def group(self, name: str) -> tuple[int, ...]:
        for group_name, indices in self.groups:
            if group_name == name:
                return indices
        raise KeyError(name)

    def dim_names(self) -> list[str]:
        """``group[offset]`` for every dim, e.g. ``qvel[0]``."""
        names = [""] * self.size
        for group, indices in self.groups:
            for offset, index in enumerate(indices):
                names[index] = f"{group}[{offset}]"
        return names

    @property
    def root_linear_velocity(self) -> tuple[int, ...]:
        """Every dim that holds the root's two linear velocities: the first two
        velocity dims, and their copies elsewhere (``root_velocity_copies``).

        For the MuJoCo and dm_control tasks the root joint comes first in
        ``qvel``. That is x and z for the planar walkers (Hopper, Walker2d,
        HalfCheetah) and x and y for Ant, Humanoid and Swimmer. Tasks whose root
        has a single linear dof (the cart-poles, Reacher, Finger) lose their
        first two velocity dims instead; see docs/envs.md, "Masks".
        """
        return tuple(sorted({*self.velocity[:2], *self.root_velocity_copies}))


def _contiguous_groups(sizes: Mapping[str, int]) -> tuple[tuple[str, tuple[int, ...]], ...]:
    groups, start = [], 0
    for name, size in sizes.items():
        if size > 0:
            groups.append((name, tuple(range(start, start + size))))
        start += size
    return tuple(groups)


def layout_from_sizes(
    sizes: Mapping[str, int],
    position_groups: tuple[str, ...],
    velocity_groups: tuple[str, ...],
    key: str | None = None,
) -> ObservationLayout:
    groups = _contiguous_groups(sizes)
    named = dict(groups)
    return ObservationLayout(
        size=sum(sizes.values()),
        groups=groups,
        position=tuple(i for g in position_groups for i in named.get(g, ())),
        velocity=tuple(i for g in velocity_groups for i in named.get(g, ())),
        key=key,
    )


def mujoco_layout(env) -> ObservationLayout:
    """Layout of a Gymnasium MuJoCo v5 env, read from ``observation_structure``."""
    unwrapped = env.unwrapped
    return _structure_layout(unwrapped.observation_structure, unwrapped.observation_space.shape[0])


def _structure_layout(
    structure: Mapping[str, int], n_obs: int, skip_leading: int = 0, key: str | None = None
) -> ObservationLayout:
    """``skip_leading`` qpos dims are moved elsewhere by a wrapping env."""
    sizes = {name: size for name, size in structure.items() if name != "skipped_qpos"}
    sizes["qpos"] -= skip_leading
    layout = layout_from_sizes(sizes, ("qpos",), ("qvel",), key=key)
    if layout.size != n_obs:
        raise ValueError(
            f"observation_structure {sizes} sums to {layout.size} dims, "
            f"but the observation has {n_obs}"
        )
    if "cvel" in layout.group_names:
        layout = dataclasses.replace(layout, root_velocity_copies=_cvel_linear_xy(layout.group("cvel")))
    return layout


def _cvel_linear_xy(cvel: tuple[int, ...]) -> tuple[int, ...]:
    """MuJoCo's ``cvel`` is one (rotation x, y, z; translation x, y, z) row per body, in world axes, taken
    at the root's subtree centre of mass. Every body of the tree moves with the root, so every row's
    translation x, y holds the root's x, y velocity (exactly, when the root only translates): all of them."""
    if len(cvel) % 6:
        raise ValueError(f"cvel has {len(cvel)} dims, not 6 per body")
    return tuple(cvel[row + offset] for row in range(0, len(cvel), 6) for offset in (3, 4))


def inverted_double_pendulum_layout(env) -> ObservationLayout:
    """InvertedDoublePendulum-v5 has no ``observation_structure``.

    Its observation is documented as cart position, sin and cos of the hinge
    angles, the clipped qvel and one constraint force; sizes come from the model.
    """
    model = env.unwrapped.model
    hinges = model.nq - 1
    sizes = {
        "cart_position": 1,
        "sin_hinge": hinges,
        "cos_hinge": hinges,
        "qvel": model.nv,
        "qfrc_constraint": 1,
    }
    return layout_from_sizes(sizes, ("cart_position", "sin_hinge", "cos_hinge"), ("qvel",))


def point_maze_layout(env) -> ObservationLayout:
    """PointMaze's ``observation`` key is the point's qpos followed by its qvel."""
    model = env.unwrapped.point_env.model
    return layout_from_sizes(
        {"qpos": model.nq, "qvel": model.nv}, ("qpos",), ("qvel",), key="observation"
    )


def ant_maze_layout(env) -> ObservationLayout:
    """AntMaze's ``observation`` key is the inner Ant's observation without x, y,
    which it moves to ``achieved_goal``."""
    ant = env.unwrapped.ant_env.unwrapped
    n_obs = env.unwrapped.observation_space["observation"].shape[0]
    return _structure_layout(ant.observation_structure, n_obs, skip_leading=2, key="observation")


def dict_layout(
    space: spaces.Dict,
    position_groups: tuple[str, ...],
    velocity_groups: tuple[str, ...],
    splits: Mapping[str, Mapping[str, int]] | None = None,
) -> ObservationLayout:
    """Layout of a dict observation flattened by ``gymnasium.spaces.flatten``.

    The flat order is the Dict space's key order (sorted by Gymnasium), which
    is exactly the order ``FlattenObservation`` uses. ``splits`` cuts a key
    that mixes quantities into named parts, called ``key.part``.
    """
    splits = splits or {}
    sizes: dict[str, int] = {}
    for name, sub in space.spaces.items():
        parts = splits.get(name)
        if parts is None:
            sizes[name] = spaces.flatdim(sub)
            continue
        if sum(parts.values()) != spaces.flatdim(sub):
            raise ValueError(f"split {dict(parts)} of key {name!r} does not sum to {spaces.flatdim(sub)}")
        sizes.update({f"{name}.{part}": size for part, size in parts.items()})
    unknown = set(position_groups + velocity_groups) - set(sizes)
    if unknown:
        raise ValueError(f"groups {sorted(unknown)} not among the observation's groups {list(sizes)}")
    return layout_from_sizes(sizes, position_groups, velocity_groups)
