"""Minari datasets as episodes (``pip install -e ".[minari]"``), what ``Demos.from_minari`` reads.

``minari_episodes(dataset)`` takes a ``MinariDataset`` or the id of a dataset on this machine
(under ``$MINARI_DATASETS_PATH``, default ``~/.minari/datasets``; nothing is downloaded) and
returns its episodes as the dicts ``Demos.from_episodes`` takes. Minari is imported when the
function runs.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from sb3_decil.errors import DemosError, missing_extra


def _import_minari() -> Any:
    try:
        import minari
    except ImportError as error:
        message = missing_extra("minari (for Demos.from_minari)", "minari", "minari[hdf5]>=0.5.4")
        raise ImportError(f"{message}. Import failed with: {error}") from error
    return minari


def minari_episodes(dataset: Any) -> list[dict[str, Any]]:
    """Every episode of a Minari dataset, in its order, as a dict for ``Demos.from_episodes``.

    Args:
        dataset: a ``minari.MinariDataset``, or the id of a local one (e.g.
            ``"sb3_decil/intersection-expert-v0"``).

    Returns:
        One dict per episode with ``observations`` (T+1), ``actions`` (T), ``rewards`` (T)
        and, when the episode's infos have ``success``, ``successes`` (T, the flag after each
        step). Observations and actions must be flat vectors (1-D Box spaces):
        :class:`~sb3_decil.errors.DemosError` otherwise.
    """
    minari = _import_minari()
    if isinstance(dataset, str):
        dataset = minari.load_dataset(dataset, download=False)
    if not isinstance(dataset, minari.MinariDataset):
        raise TypeError(
            f"dataset must be a minari.MinariDataset or a dataset id, got {type(dataset).__name__}"
        )
    from gymnasium import spaces

    for what, space in (
        ("observation", dataset.spec.observation_space),
        ("action", dataset.spec.action_space),
    ):
        if space is not None and not (isinstance(space, spaces.Box) and len(space.shape) == 1):
            raise DemosError(
                f"Minari dataset {dataset.spec.dataset_id!r} has {what} space {space}; sb3_decil "
                "needs flat vectors (1-D Box spaces)"
            )
    episodes = []
    for episode in dataset.iterate_episodes():
        for what, value in (("observations", episode.observations), ("actions", episode.actions)):
            if not isinstance(value, np.ndarray):
                raise DemosError(
                    f"Minari episode {episode.id} has {type(value).__name__} {what}; sb3_decil "
                    "needs flat vectors (flatten Dict/Tuple spaces when collecting)"
                )
        record: dict[str, Any] = {
            "observations": episode.observations,
            "actions": episode.actions,
            "rewards": episode.rewards,
        }
        success = episode.infos.get("success") if isinstance(episode.infos, dict) else None
        if success is not None:
            flags = np.asarray(success).astype(bool).reshape(-1)
            record["successes"] = flags[1:] if len(flags) == len(episode.actions) + 1 else flags
        episodes.append(record)
    if not episodes:
        raise DemosError(f"Minari dataset {dataset.spec.dataset_id!r} has no episodes")
    return episodes
