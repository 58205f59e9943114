"""Write episodes as a Minari dataset, all or nothing.

Minari stores a dataset at ``<root>/<namespace>/<name>-v<N>/data/`` and keeps
its id inside ``metadata.json``, so the dataset is created under its final id in
a hidden temporary root on the same filesystem (``<root>/.partial/<pid>-*``,
which Minari's listing skips), then its folder is renamed into place. A run cut
off before the rename leaves only the temporary root, which a later write
removes once its process is gone.
"""

from __future__ import annotations

import os
import shutil
import tempfile
import warnings
from collections.abc import Iterator, Sequence
from contextlib import contextmanager, suppress
from pathlib import Path

import minari
from minari.data_collector import EpisodeBuffer
from minari.dataset.minari_dataset import parse_dataset_id
from minari.namespace import create_namespace, list_local_namespaces
from minari.storage import get_dataset_path

from offline_data.rollout import Episode
from rl_common.io import pid_alive

PARTIAL_DIR = ".partial"
AUTHOR = "futuredd offline_data"


def datasets_root(root: str | os.PathLike | None = None) -> Path:
    """``root``, else ``$MINARI_DATASETS_PATH``, else Minari's default (~/.minari/datasets), as an
    absolute path: Minari joins a relative root onto itself."""
    if root is not None:
        return Path(root).resolve()
    with minari_root(None):
        return Path(get_dataset_path())


@contextmanager
def minari_root(root: str | os.PathLike | None) -> Iterator[None]:
    """Point Minari (which reads MINARI_DATASETS_PATH at each call) at ``root`` for a while."""
    old = os.environ.get("MINARI_DATASETS_PATH")
    if root is not None:
        os.environ["MINARI_DATASETS_PATH"] = str(Path(root).resolve())
    try:
        yield
    finally:
        if old is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = old


def to_buffers(episodes: Sequence[Episode]) -> list[EpisodeBuffer]:
    return [EpisodeBuffer(id=i, seed=ep.seed, observations=ep.observations, actions=ep.actions,
                          rewards=ep.rewards, terminations=ep.terminations, truncations=ep.truncations)
            for i, ep in enumerate(episodes)]


def clean_stale_partials(root: Path) -> list[Path]:
    """Remove the temporary roots of writes whose process no longer runs."""
    removed = []
    for path in sorted((root / PARTIAL_DIR).glob("*")):
        pid = path.name.split("-", 1)[0]
        if pid.isdigit() and not pid_alive(int(pid)):
            shutil.rmtree(path, ignore_errors=True)
            removed.append(path)
    return removed


def check_absent(dataset_id: str, root: Path, force: bool) -> None:
    path = root / dataset_id
    if path.exists() and not force:
        raise FileExistsError(f"dataset {dataset_id!r} already exists at {path}; pass force=True (--force) "
                              f"to replace it")


def write_dataset(dataset_id: str, episodes: Sequence[Episode], env_id: str, *, ref_scores: tuple[float, float],
                  root: str | os.PathLike | None = None, force: bool = False, algorithm_name: str = "",
                  description: str = "") -> Path:
    """Create ``dataset_id`` under ``root`` from ``episodes``; return its folder.

    ``env_id`` is the full-state base env, so that ``recover_environment`` works;
    ``ref_scores`` (min, max) make ``minari.get_normalized_score`` work.
    """
    if not episodes:
        raise ValueError(f"no episodes to write for {dataset_id!r}")
    root = datasets_root(root)
    root.mkdir(parents=True, exist_ok=True)
    check_absent(dataset_id, root, force)
    clean_stale_partials(root)
    tmp_root = _make_partial_root(root)
    try:
        with minari_root(tmp_root), warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=".*is set to None.*", category=UserWarning)
            dataset = minari.create_dataset_from_buffers(
                dataset_id, buffer=to_buffers(episodes), env=env_id, eval_env=env_id,
                ref_min_score=float(ref_scores[0]), ref_max_score=float(ref_scores[1]), data_format="hdf5",
                algorithm_name=algorithm_name, author=AUTHOR, description=description)
            if any(ep.metadata for ep in episodes):  # beside the seed, in each episode's attributes
                dataset.storage.update_episode_metadata([dict(ep.metadata) for ep in episodes])
        final = root / dataset_id
        _ensure_namespace(dataset_id, root)
        _replace_dir(tmp_root / dataset_id, final, force, trash=tmp_root / "old")
        return final
    finally:
        shutil.rmtree(tmp_root, ignore_errors=True)
        with suppress(OSError):  # left in place while another write uses it
            (root / PARTIAL_DIR).rmdir()


def _make_partial_root(root: Path) -> Path:
    """A fresh ``<root>/.partial/<pid>-*``; a concurrent write may remove an empty ``.partial`` at any time."""
    while True:
        (root / PARTIAL_DIR).mkdir(exist_ok=True)
        try:
            return Path(tempfile.mkdtemp(prefix=f"{os.getpid()}-", dir=root / PARTIAL_DIR))
        except FileNotFoundError:  # removed between the two calls: make it again
            continue


def _ensure_namespace(dataset_id: str, root: Path) -> None:
    namespace = parse_dataset_id(dataset_id)[0]
    if namespace is None:
        return
    with minari_root(root):
        if namespace not in list_local_namespaces():
            create_namespace(namespace)


def _replace_dir(new: Path, final: Path, force: bool, trash: Path) -> None:
    final.parent.mkdir(parents=True, exist_ok=True)
    if final.exists():
        check_absent(final.name, final.parent, force)  # another run may have written it meanwhile
        os.replace(final, trash)
    os.replace(new, final)
