"""``gcrl export RUN --format minari|lerobot --out DIR``: an archive as a training dataset.

The episodes are streamed from the MCAP archive into each library's own writer, one at
a time, so an archive larger than memory exports in the memory of one episode:

- **Minari** (``minari.create_dataset_from_buffers`` fed by a generator of
  ``EpisodeBuffer``): the env's observation and action spaces (from the run's config in
  the archive's metadata), T+1 observations and T actions per episode (the archive's
  own alignment), per-step infos (policy version, log-probability, value, mask age) and
  per-episode metadata (goal, prompt, objects, mask source, policy versions, success).
  Written lossless (no JPEG): masks must stay exact. The env's gymnasium spec
  (``env.id``'s, ``gcrl/ReachGrasp-v0`` by default, with the run's env config) is stored too, so
  ``dataset.recover_environment()`` makes the env (:func:`env_spec`).
- **LeRobot**: not offered. Every ``lerobot`` 0.4.x release on PyPI pins ``torch<2.11``
  (0.4.0 to 0.4.3: ``torch<2.8``), ``opencv-python-headless<4.13``, ``packaging<26`` and
  ``huggingface-hub<0.36``; this project runs torch 2.13.0, OpenCV 5.1 and
  huggingface-hub 2.x, so the two cannot share an environment (``LEROBOT_CONFLICT``,
  docs/archive.md). ``--format lerobot`` says so instead of installing a second torch.

Which episodes: every finished one, or ``--episodes`` (the ``#`` column of ``gcrl inspect
--episodes``), ``--only-success``, ``--goal``; cut-off episodes (no final observation)
are never exported.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

FORMATS = ("minari", "lerobot")
INSTALL = {"minari": ".venv/bin/pip install -e '.[minari]'"}
# Checked with `pip install --dry-run lerobot torch==2.13.0` in a fresh venv (December 2026).
LEROBOT_CONFLICT = (
    "--format lerobot is not available: every lerobot 0.4.x release requires torch<2.11 (0.4.0-0.4.3: "
    "torch<2.8), opencv-python-headless<4.13, packaging<26 and huggingface-hub<0.36, and this project "
    "runs torch 2.13.0, opencv-python-headless 5.1 and huggingface-hub 2.x, so pip cannot install both "
    "in one environment (docs/archive.md, 'Exporting datasets'). Export to Minari (--format minari) and "
    "convert in a separate lerobot environment, reading the Minari dataset with minari.load_dataset."
)


class ExportError(Exception):
    """An export that cannot be done; the text says why and what to do."""


def require(extra: str, module: str) -> Any:
    """Import ``module`` of an optional extra, or say which install command brings it."""
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise ExportError(f"--format {extra} needs the optional '{extra}' dependencies ({exc.name or module} "
                          f"is not installed); install them with: {INSTALL[extra]}") from None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The dataset formats' own flags (``gcrl export`` adds them beside its video flags)."""
    parser.add_argument("--format", choices=["video", *FORMATS], default="video",
                        help="video (default: --episode K rendered to .mp4/.gif/.png), or a dataset: "
                             "minari, written under --out DIR (lerobot: see docs/archive.md)")
    parser.add_argument("--episodes", nargs="+", default=None, metavar="K",
                        help="datasets: only these episodes (the # column of `gcrl inspect PATH --episodes`; "
                             "ranges like 3-9 too)")
    parser.add_argument("--only-success", action="store_true", help="datasets: only successful episodes")
    parser.add_argument("--goal", default=None, help="datasets: only episodes with this goal object")
    parser.add_argument("--dataset-id", default=None,
                        help="datasets: the dataset's id (Minari: namespace/name-vN, default gcrl/<run id>-v0)")


# --- which episodes ----------------------------------------------------------------------
def parse_episode_numbers(items: list[str]) -> set[int]:
    numbers: set[int] = set()
    for item in items:
        match = re.fullmatch(r"(\d+)(?:-(\d+))?", item.strip())
        if match is None:
            raise ExportError(f"--episodes {item!r}: give episode numbers (the # column of `gcrl inspect "
                              "--episodes`) or ranges such as 3-9")
        first, last = int(match.group(1)), int(match.group(2) or match.group(1))
        numbers.update(range(first, last + 1))
    return numbers


@dataclass
class Selection:
    """The episodes to export, numbered as ``gcrl inspect --episodes`` numbers them."""

    numbered: list[tuple[int, Any]]  # (#, EpisodeInfo), complete episodes only, in archive order
    metadata: dict[str, str]  # the first file's gcrl.archive metadata
    config: Any  # the run's SystemConfig

    @property
    def steps(self) -> int:
        return sum(info.steps for _, info in self.numbered)


def select(path: str, args: argparse.Namespace) -> Selection:
    from deploy.inspect_cmd import numbered_infos
    from protocol.config import SystemConfig
    from protocol.config_loading import from_dict

    reports: list = []
    infos = numbered_infos(path, reports)
    wanted = parse_episode_numbers(args.episodes) if args.episodes else None
    if wanted is not None:
        missing = sorted(k for k in wanted if not 0 <= k < len(infos))
        if missing:
            raise ExportError(f"--episodes {missing[:5]} not in 0..{len(infos) - 1} (see `gcrl inspect {path} "
                              "--episodes`)")
        cut_off = sorted(k for k in wanted if infos[k].summary is None)
        if cut_off:
            raise ExportError(f"episodes {cut_off[:5]} were cut off (no final observation) and cannot be exported")
    numbered = [(k, info) for k, info in enumerate(infos)
                if info.summary is not None
                and (wanted is None or k in wanted)
                and (not args.only_success or info.summary.success)
                and (args.goal is None or info.summary.goal == args.goal)]
    if not numbered:
        raise ExportError(f"no finished episode in {path} matches the filters (see `gcrl inspect {path} "
                          "--episodes`)")
    metadata = next((r.metadata for r in reports if r.metadata), {})
    try:
        config = from_dict(SystemConfig, json.loads(metadata.get("resolved_config", "{}")))
    except (ValueError, TypeError) as exc:
        raise ExportError(f"{path}: the archive's resolved_config does not read as a gcrl config ({exc})") from None
    return Selection(numbered, metadata, config)


def stream(selection: Selection) -> Iterator[tuple[int, Any]]:
    """(#, Episode) of each selected episode, file by file: one decoded episode in memory at a time."""
    from protocol.archive.reader import iter_episodes

    by_file: dict[str, dict[tuple[int, int, int], int]] = {}
    for number, info in selection.numbered:
        by_file.setdefault(info.path, {})[(info.actor_id, info.env_id, info.episode)] = number
    for file, keys in by_file.items():
        for episode in iter_episodes(file):
            number = keys.get((episode.info.actor_id, episode.info.env_id, episode.info.episode))
            if number is not None:
                yield number, episode


# --- what every format needs -------------------------------------------------------------
def mask_source(config: Any) -> str:
    """Where the episodes' goal masks came from, in words a dataset user can filter on."""
    from deploy.evaluate import trained_mask_source

    source = trained_mask_source(config)
    return f"detector:{config.detector.backend}" if source == "detector" else source


def spaces(config: Any) -> tuple[Any, Any]:
    """The env's observation (Dict) and action (Box) spaces, as ``actors.sim`` builds them."""
    import gymnasium as gym

    from protocol.config import ALL_OBJECTS
    from protocol.spaces import action_dim, observation_shapes

    shapes = observation_shapes(config.env)
    boxes = {}
    for key, shape in shapes.items():
        if key == "proprio":
            boxes[key] = gym.spaces.Box(-np.inf, np.inf, shape, np.float32)
        elif key == "goal_onehot":
            boxes[key] = gym.spaces.Box(0.0, 1.0, (len(ALL_OBJECTS),), np.float32)
        else:
            boxes[key] = gym.spaces.Box(0, 255, shape, np.uint8)
    return gym.spaces.Dict(boxes), gym.spaces.Box(-1.0, 1.0, (action_dim(config.env),), np.float32)


def observations(episode: Any, observation_space: Any) -> dict[str, np.ndarray]:
    """The episode's T+1 observations per key of the space, checked against it."""
    from protocol.config import ALL_OBJECTS

    steps = len(episode.actions)
    out = {}
    for key, space in observation_space.spaces.items():
        if key == "goal_onehot":  # not archived: the goal's name is in the summary (docs/archive.md)
            onehot = np.zeros((steps + 1, len(ALL_OBJECTS)), np.float32)
            onehot[:, ALL_OBJECTS.index(episode.summary.goal)] = 1.0
            out[key] = onehot
            continue
        array = episode.observations.get(key)
        where = f"{episode.info.path}: actor {episode.info.actor_id} env {episode.info.env_id} " \
                f"episode {episode.info.episode}"
        if array is None:
            raise ExportError(f"{where} has no '{key}' observations, which the run's config (goal_mode "
                              "and image size in the archive's metadata) says it should have")
        if array.shape != (steps + 1, *space.shape):
            raise ExportError(f"{where}: '{key}' is {array.shape}, the run's config says {(steps + 1, *space.shape)}"
                              " (T+1 observations of the env's space); was the archive written with another config?")
        out[key] = array.astype(space.dtype, copy=False)
    return out


def episode_metadata(number: int, episode: Any, source: str) -> dict[str, Any]:
    s = episode.summary
    return {
        "archive_index": number, "archive_file": Path(episode.info.path).name, "actor_id": episode.info.actor_id,
        "env_id": episode.info.env_id, "archive_episode": episode.info.episode, "goal": s.goal, "prompt": s.prompt,
        "objects": json.dumps(list(s.objects)), "n_objects": s.n_objects, "mask_source": source,
        "policy_version_first": int(episode.info.policy_versions[0]),
        "policy_version_last": int(episode.info.policy_versions[1]), "success": bool(s.success),
        "touched": bool(s.touched), "episode_return": float(s.episode_return), "eval": bool(s.eval),
        "seed": int(s.seed),
    }


def env_spec(config: Any) -> Any:
    """The gymnasium spec of the run's env (``env.id``'s, e.g. ``gcrl/ReachGrasp-v0``, with the
    run's EnvConfig as kwargs), stored in the dataset so ``dataset.recover_environment()`` makes that env.

    A run whose masks came from the detector service has ``mask_source = "external"``: the
    env alone would give empty masks, so the recovered env draws its own ground-truth masks
    (``"gt"``); the episode metadata's ``mask_source`` says where the recorded masks came from."""
    from gymnasium.envs.registration import EnvSpec

    from actors.env_factory import env_spec as registered_spec
    from protocol.config_loading import to_dict

    kwargs = to_dict(config.env)
    if kwargs.get("mask_source") == "external":
        kwargs["mask_source"] = "gt"
    registered = registered_spec(config.env.id)
    return EnvSpec(id=registered.id, entry_point=registered.entry_point, kwargs=kwargs, max_episode_steps=None)


def default_name(selection: Selection) -> str:
    run_id = selection.metadata.get("run_id") or selection.config.run.id or "run"
    return re.sub(r"[^A-Za-z0-9_]+", "_", run_id).strip("_") or "run"


# --- Minari --------------------------------------------------------------------------------
@contextmanager
def minari_root(directory: Path) -> Iterator[None]:
    """Minari writes under ``MINARI_DATASETS_PATH``: point it at ``--out`` for the write only."""
    before = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(directory)
    try:
        yield
    finally:
        if before is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = before


def write_minari(selection: Selection, out: Path, dataset_id: str | None,
                 on_episode: Callable[[], None] | None = None) -> dict[str, Any]:
    minari = require("minari", "minari")
    require("minari", "h5py")  # Minari's hdf5 storage; a bare `pip install minari` lacks it
    from minari.data_collector import EpisodeBuffer
    from minari.dataset.minari_dataset import parse_dataset_id

    dataset_id = dataset_id or f"gcrl/{default_name(selection)}-v0"
    try:
        parse_dataset_id(dataset_id)
    except ValueError:
        raise ExportError(f"--dataset-id {dataset_id!r}: Minari ids look like namespace/name-v0 "
                          "(letters, digits, - and _; a namespace of two characters or more)") from None
    out.mkdir(parents=True, exist_ok=True)
    target = out / dataset_id
    if target.exists():
        raise ExportError(f"{target} already exists; remove it or give another --out or --dataset-id")
    observation_space, action_space = spaces(selection.config)
    source = mask_source(selection.config)
    metadata: list[dict[str, Any]] = []
    streaming_from: list[float] = []  # when Minari first asked for an episode: start-up ends there

    def buffers() -> Iterator[EpisodeBuffer]:
        streaming_from.append(time.perf_counter())
        for number, episode in stream(selection):
            metadata.append(episode_metadata(number, episode, source))
            if on_episode is not None:  # a progress bar
                on_episode()
            steps = len(episode.actions)
            # Minari's infos hold T+1 entries, the first from reset(): infos[t + 1] describes step t.
            infos = {"policy_version": np.concatenate([[episode.policy_versions[0]], episode.policy_versions]),
                     "log_prob": np.concatenate([[0.0], episode.log_probs]).astype(np.float32),
                     "value": np.concatenate([[0.0], episode.values]).astype(np.float32),
                     "mask_age": np.concatenate([[0], episode.mask_age]).astype(np.int32)}
            yield EpisodeBuffer(id=len(metadata) - 1, seed=int(episode.summary.seed),
                                observations=observations(episode, observation_space),
                                actions=episode.actions.reshape(steps, *action_space.shape),
                                rewards=episode.rewards.astype(np.float64), terminations=episode.terminated,
                                truncations=episode.truncated, infos=infos)

    import warnings

    import gymnasium as gym

    config = selection.config
    # Made once here: Minari reads the spec from a made env (and would otherwise make one
    # itself and leave it open); the spaces it declares are checked against the archive's.
    env = gym.make(env_spec(config))
    try:
        if env.observation_space != observation_space or env.action_space != action_space:
            raise ExportError("the env the run's config makes has other spaces than the archive's "
                              f"({env.observation_space} / {env.action_space}); was it written by another gcrl?")
        with minari_root(out), warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # reminders of fields we set or cannot know (eval_env)
            dataset = minari.create_dataset_from_buffers(
                dataset_id, buffers(), env=env, observation_space=observation_space, action_space=action_space,
                algorithm_name=f"gcrl ({selection.metadata.get('run_id', '?')})", author="gcrl export",
                author_email="-", code_permalink=f"gcrl {selection.metadata.get('git_commit', '')}".strip(),
                description=(f"gcrl rollout archive of run {selection.metadata.get('run_id', '?')}: UR10e "
                             f"reach-and-grasp, control {config.env.control}, goal_mode {config.env.goal_mode}, "
                             f"{config.env.n_objects} object(s), {config.env.image_size}px camera; episode "
                             "metadata holds goal, prompt, mask source, policy versions and success"),
                data_format="hdf5", jpeg_encoding=False)
            dataset.storage.update_episode_metadata(metadata, range(len(metadata)))
        finished = time.perf_counter()
    except BaseException:
        shutil.rmtree(target, ignore_errors=True)  # never leave a half-written dataset Minari would load
        raise
    finally:
        env.close()
    return {"dataset_id": dataset_id, "path": str(target), "episodes": dataset.total_episodes,
            "steps": dataset.total_steps, "writing_s": finished - (streaming_from or [finished])[0]}


def run(args: argparse.Namespace) -> int:
    """``gcrl export PATH --format minari --out DIR``."""
    import sys

    from protocol.archive.reader import ArchiveError
    from protocol.progress import bars_wanted, progress_bar

    out = Path(args.out)
    started = time.perf_counter()
    try:
        selection = select(args.path, args)
        if args.format == "minari":
            with progress_bar("export: episodes", len(selection.numbered), bars_wanted()) as bar:
                written = write_minari(selection, out, args.dataset_id, on_episode=bar.advance)
        else:
            raise ExportError(LEROBOT_CONFLICT)
    except (ExportError, ArchiveError) as exc:
        print(f"gcrl export: error: {exc}", file=sys.stderr)
        return 2
    seconds = time.perf_counter() - started
    # Per step of the export itself (read, decode, check, write): start-up (imports, reading
    # the archive's index, making the env) is paid once and would swamp a small export's figure.
    writing_s = written["writing_s"]
    print(f"wrote {args.format} dataset {written['dataset_id']} to {written['path']}: {written['episodes']} "
          f"episodes, {written['steps']} steps in {seconds:.1f} s: start-up {seconds - writing_s:.1f} s, "
          f"then {1000 * writing_s / max(written['steps'], 1):.2f} s per 1,000 steps")
    print(f"load it with:  MINARI_DATASETS_PATH={out} python -c \"import minari; "
          f"ds = minari.load_dataset('{written['dataset_id']}'); print(ds.total_episodes)\"")
    print(f"           or  minari.MinariDataset('{written['path']}/data')  (no variable needed)")
    print("the env: ds.recover_environment() (the run's env.id with its env config)")
    return 0
