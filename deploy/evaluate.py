"""``gcrl eval CHECKPOINT``: success rates of a trained policy, with intervals.

The policy runs through the same actor processes as in training (the detector service
answers mask requests, the archive records rollouts), on a run id of its own, so an
evaluation never mixes with training traffic. This process stands in for the learner:
it answers the actors' query for the newest weights with the checkpoint's.

Each actor k is its own shard: run id ``<eval id>-a<k>``, its own detector service when
masks come from one, and a fixed share of the episodes (split evenly over its envs).
Nothing one shard does changes another's episodes, and env seeds come from the
evaluation stream (``actors.process.env_seed(..., purpose="eval")``), never the training
one; with ``--deterministic`` (mean actions, synchronous masks) the same checkpoint and
flags give the same episodes.

Success is reported under both criteria: both pads on the goal (training's) and any pad
(``touched``, the paper's evaluation table), each with a 95% Wilson interval, overall
and per goal object. With detector masks it also says how often the chosen box was on
the goal, on a distractor or missing (IoU 0.5 against ground truth), and splits the
failures into those where the detector mostly saw the goal (the policy failed) and the
rest (the detector misled it).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import queue
import signal
import sys
import time
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from protocol.config import DETECTOR_BACKENDS, trained_masks
from protocol.config_loading import ConfigError, with_settings
from protocol.role import handle_signals

log = logging.getLogger("gcrl.eval")
REAL_DETECTORS = tuple(name for name, spec in DETECTOR_BACKENDS.items() if spec.needs_frame)


# --- the evaluation's config -------------------------------------------------------------
def trained_mask_source(config: Any) -> str:
    """'gt', 'detector' or 'none' (one-hot / goal image): what masks the run trained on."""
    return trained_masks(config.goal_condition)


def run_dir_of(checkpoint_file: Path) -> Path:
    return checkpoint_file.parent.parent if checkpoint_file.parent.name == "checkpoints" else checkpoint_file.parent


def load_training(checkpoint: str) -> tuple[Path, dict[str, Any], dict[str, Any]]:
    """-> (checkpoint file, checkpoint content, the run's config as a dict)."""
    from learner.checkpoint import find_checkpoint, load_checkpoint
    from protocol.config_loading import read_toml

    file = find_checkpoint(checkpoint)
    content = load_checkpoint(file)
    config = content.get("config")
    if not config:
        toml = run_dir_of(file) / "config.toml"
        if not toml.is_file():
            raise ConfigError(f"{file} holds no config and {toml} does not exist; give the run's config with --set")
        config = read_toml(toml)
    return file, content, config


def eval_config(train: dict[str, Any], objects: str, n_objects: int | None, mask_source: str | None,
                deterministic: bool, actors: int, overrides: list[str], eval_dir: str,
                mask_sync: str = "block", detector_latency_ms: float | None = None
                ) -> tuple[Any, list[str], str, str]:
    """The training config turned into the evaluation's.

    Masks that come through the detector service come with the evaluation's timing
    (``mask_sync``, the detector's latency, no tracking), never the one the policy trained
    with: a policy trained on ground truth and one trained on detector masks are compared
    on the same masks (a fair Table 2). ``block`` (the default) gives each step this frame's
    mask; ``latest`` / ``bounded`` need the detector's latency said
    (``detector_latency_ms``, or ``--set detector.latency_ms=...``).

    -> (SystemConfig, notes for the user, the mask source used, the one trained with).
    """
    import copy

    from protocol.config import SystemConfig, resolve_objects
    from protocol.config_loading import apply_overrides, from_dict

    trained = from_dict(SystemConfig, copy.deepcopy(train))
    data = copy.deepcopy(train)
    notes: list[str] = []
    names = resolve_objects(objects)
    n = n_objects if n_objects is not None else min(trained.env.n_objects, len(names))
    sets = [f"env.objects={json.dumps(objects)}", f"env.n_objects={n}", f"actors.count={actors}",
            f"actors.deterministic={str(deterministic).lower()}", f"run.dir={json.dumps(eval_dir)}",
            "run.time_budget_s=0", "zenoh.connect=[]", "zenoh.hub_port=0"]
    source = trained_mask_source(trained)
    wanted = mask_source or source
    if source == "none":
        if mask_source:
            notes.append(f"--mask-source {mask_source} ignored: the policy is conditioned on {trained.env.goal_mode}")
        wanted = "none"
    else:
        if wanted == "gt" and trained.actors.mask_sync == "gt_local":
            pass  # ground truth in the actor, as in training
        else:
            sets += _mask_timing_sets(mask_sync, detector_latency_ms, overrides, notes)
            if deterministic:  # a reply late on a loaded machine would change the episode: wait longer
                sets.append(f"actors.mask_timeout_s={max(30.0, trained.actors.mask_timeout_s)}")
                if mask_sync != "block":
                    notes.append(f"masks: mask_sync={mask_sync}: the episodes depend on timing and need not repeat")
            if wanted == "gt":
                sets.append("detector.backend=oracle")
            elif trained.detector.backend not in REAL_DETECTORS:
                sets.append("detector.backend=noisy_oracle")
    config = from_dict(SystemConfig, apply_overrides(apply_overrides(data, sets), overrides))
    if wanted != "none" and config.uses_detector_service:
        backend = config.detector.backend
        if backend == "noisy_oracle":
            notes.append("detector: noisy_oracle stands in for G.DINO (no detector model available: "
                         "set detector.backend=grounding_dino and detector.model_dir for the real one)")
        elif backend in REAL_DETECTORS and not config.detector.model_dir:
            raise ConfigError(f"detector.backend = {backend!r} needs detector.model_dir (a local model "
                              "directory); or evaluate with --set detector.backend=noisy_oracle")
    return config, notes, wanted, source


EVAL_MASK_SYNC = ("block", "latest", "bounded")
_LATENCY_KEYS = ("detector.latency_ms", "detector.latency_per_image_ms")


def _mask_timing_sets(mask_sync: str, latency_ms: float | None, overrides: list[str], notes: list[str]) -> list[str]:
    """Overrides giving every evaluation through the service the same mask timing."""
    from protocol.config_loading import parse_override

    given = {".".join(key): value for key, value in (parse_override(o) for o in overrides)}
    mask_sync = str(given.get("actors.mask_sync", mask_sync))  # --set wins, as it does for every key
    if mask_sync not in EVAL_MASK_SYNC:
        raise ConfigError(f"--mask-sync {mask_sync!r}: evaluations use one of {', '.join(EVAL_MASK_SYNC)}")
    sets = [f"actors.mask_sync={mask_sync}", "actors.mask_tracking=off"]
    said = any(key in given for key in _LATENCY_KEYS)
    if latency_ms is not None:
        sets += [f"detector.latency_ms={float(latency_ms)}", "detector.latency_per_image_ms=0.0"]
    elif mask_sync == "block":
        # Each step waits for this frame's mask: the detector's speed changes the wall time, not the masks.
        sets += ["detector.latency_ms=0.0", "detector.latency_per_image_ms=0.0"]
    elif not said:
        raise ConfigError(f"--mask-sync {mask_sync} makes the masks as stale as the detector is slow: say how slow "
                          "with --detector-latency-ms (120: G.DINO Swin-T, 40: its TensorRT build; see "
                          "deploy/configs/slow_detector.toml), the same for every policy compared")
    notes.append(f"masks: mask_sync={mask_sync} for every policy, whatever timing it trained with"
                 + (" (this frame's mask each step)" if mask_sync == "block" else ""))
    return sets


def mask_timing(config: Any, episodes: list[Any]) -> dict[str, Any]:
    """How fresh the evaluation's masks were: its settings and the mask age measured (steps)."""
    if config.env.goal_mode != "mask":
        return {}
    steps = sum(e.length for e in episodes)
    timing: dict[str, Any] = {
        "mask_sync": config.actors.mask_sync,
        "mean_mask_age": sum(e.mean_mask_age * e.length for e in episodes) / steps if steps else float("nan"),
    }
    if not config.uses_detector_service:
        return timing
    timing.update(mask_tracking=config.actors.mask_tracking, detector_backend=config.detector.backend,
                  max_batch=config.detector.max_batch, max_wait_ms=config.detector.max_wait_ms,
                  gather=config.detector.gather)
    if config.actors.mask_sync == "bounded":
        timing["max_mask_age"] = config.actors.max_mask_age
    if config.detector.backend == "noisy_oracle":  # a real model's latency is its own
        timing.update(detector_latency_ms=config.detector.latency_ms,
                      detector_latency_per_image_ms=config.detector.latency_per_image_ms)
    return timing


# --- running it ------------------------------------------------------------------------
def episode_targets(total: int, actors: int, envs: int) -> list[list[int]]:
    """Episodes per (actor, env): as even as possible, fixed by the flags alone."""
    per_actor = [total // actors + (k < total % actors) for k in range(actors)]
    return [[q // envs + (i < q % envs) for i in range(envs)] for q in per_actor]


class EvalError(RuntimeError):
    """The evaluation could not finish (a process died, or it ran out of time)."""


def run_episodes(config: Any, state: bytes, version: int, architecture: dict, episodes: int,
                 timeout_s: float, progress: Any = None, counted: Any = None) -> list[Any]:
    """Spawn the shards, serve weights, collect exactly ``episodes`` episodes, stop everything.
    ``progress(text)`` every 10 s; ``counted(done)`` at each episode kept (a progress bar)."""
    from deploy.processes import ManagedProcess
    from protocol import keys
    from protocol.messages import Control
    from protocol.session import free_port, open_session, subscribe

    actors, envs = config.actors.count, config.actors.envs_per_actor
    hub = f"tcp/127.0.0.1:{free_port()}"
    logs = Path(config.run_dir) / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    shards = _shards(config, hub)
    ids = [s.run.id for s in shards]
    session = open_session(config.zenoh, listen=[hub], connect=[])
    inbox: queue.Queue[bytes] = queue.Queue()
    subs = [subscribe(session, keys.episodes(i), lambda s: inbox.put(s.payload.to_bytes())) for i in ids]
    collection = _Collection(episodes, actors, envs, [session.declare_publisher(keys.control(i)) for i in ids])
    weights = _serve_weights(session, ids, state, version, architecture)
    detectors = [ManagedProcess("detector", f"detector{k}", {"name": f"detector{k}"}, str(logs / f"detector{k}.log"))
                 for k in range(actors) if config.uses_detector_service]
    workers = [ManagedProcess("actor", f"actor{k}", {"actor_id": k, "is_eval": True,
                                                     "max_episodes": sum(collection.targets[k]) if envs == 1 else 0},
                              str(logs / f"actor{k}.log")) for k in range(actors)]
    started = time.monotonic()
    signals = handle_signals(signal.default_int_handler, (signal.SIGTERM,))  # SIGTERM as KeyboardInterrupt
    signals.__enter__()
    try:
        for proc, shard in zip(detectors, shards):
            proc.start(shard)
        _wait_for_detectors(session, ids, detectors, deadline=started + min(timeout_s, 180.0))
        for proc, shard in zip(workers, shards):
            proc.start(shard)
        watch = _Watch(started, timeout_s, max(180.0, config.env.max_steps * 1.0), logs, progress, counted)
        _collect(collection, inbox, [*enumerate(detectors), *enumerate(workers)], watch)
    finally:
        for control in collection.controls:
            try:
                control.put(Control(command="stop", reason="evaluation over").encode())
            except Exception as exc:  # the session may be closing; SIGTERM follows anyway
                log.warning("could not publish stop: %s", exc)
        for proc in workers + detectors:
            proc.stop(timeout_s=10.0)
        signals.__exit__(None, None, None)
        weights.close()
        for sub in subs:
            sub.undeclare()
        session.close()
    return [collection.kept[key] for key in sorted(collection.kept)]


def _shards(config: Any, hub: str) -> list[Any]:
    """One config per actor: its own run id (its own keys), detector seed, all on the hub."""
    return [with_settings(config, {"run.id": f"{config.run.id}-a{k}", "detector.seed": config.detector.seed + k,
                                   "zenoh.connect": [hub]})
            for k in range(config.actors.count)]


def _serve_weights(session: Any, ids: list[str], state: bytes, version: int, architecture: dict) -> Any:
    """The checkpoint's policy for every shard's ``latest_weights`` query."""
    from protocol.messages import PolicyWeights
    from protocol.weights_answer import LatestWeights

    weights = LatestWeights(session, ids, name="eval-weights")
    for run_id in ids:
        weights.set(run_id, PolicyWeights(run_id=run_id, version=version, state=state,
                                          architecture={a: int(v) for a, v in architecture.items()}).encode(), version)
    return weights


class _Collection:
    """The episodes kept, per (actor, env, episode): each env's first ``targets`` evaluation episodes."""

    def __init__(self, episodes: int, actors: int, envs: int, controls: list[Any]) -> None:
        self.episodes, self.actors, self.envs, self.controls = episodes, actors, envs, controls
        self.targets = episode_targets(episodes, actors, envs)
        self.kept: dict[tuple[int, int, int], Any] = {}
        self.stopped: set[int] = set()  # actors told to stop: they have all their episodes

    def take(self, payload: bytes) -> bool:
        """One episode report -> whether it was kept; an actor with all its episodes is stopped."""
        from protocol.codec import ProtocolError
        from protocol.messages import Control, EpisodeReport

        try:
            summary = EpisodeReport.decode(payload).summary
        except ProtocolError as exc:
            log.warning("ignored a malformed episode report: %s", exc)
            return False
        k, i = summary.actor_id, summary.env_id
        kept = 0 <= k < self.actors and 0 <= i < self.envs and summary.episode < self.targets[k][i] and summary.eval
        if kept:
            self.kept[(k, i, summary.episode)] = summary
        for k in range(self.actors):
            done = sum(1 for key in self.kept if key[0] == k)
            if done >= sum(self.targets[k]) and k not in self.stopped:
                self.controls[k].put(Control(command="stop", reason="evaluation episodes done").encode())
                self.stopped.add(k)
        return kept


@dataclass
class _Watch:
    """What ends an evaluation early (its time, a stall) and how often it says how far it is."""

    started: float
    timeout_s: float
    stall_s: float
    logs: Path
    progress: Any = None
    counted: Any = None


def _collect(collection: _Collection, inbox: queue.Queue[bytes], processes: list[tuple[int, Any]],
             watch: _Watch) -> None:
    """Take episode reports until every episode is in; EvalError on a timeout, a stall or a dead process."""
    episodes = collection.episodes
    exited: dict[str, float] = {}
    last_arrival = last_print = time.monotonic()
    while len(collection.kept) < episodes:
        try:
            payload = inbox.get(timeout=0.5)
        except queue.Empty:
            payload = None
        now = time.monotonic()
        # Checked on every pass, not only when reports pause: tiny episodes on a fast
        # machine report more often than every 0.5 s and would never let it be seen.
        if now - watch.started > watch.timeout_s:
            raise EvalError(f"evaluation timed out after {watch.timeout_s:.0f} s with {len(collection.kept)}/"
                            f"{episodes} episodes; raise --timeout-s or see the logs in {watch.logs}")
        if payload is not None:
            if collection.take(payload):
                last_arrival = now
                if watch.counted is not None:
                    watch.counted(len(collection.kept))
            continue
        _check_exits(processes, collection.stopped, exited, now)
        if now - last_arrival > watch.stall_s:
            raise EvalError(f"no episode finished for {watch.stall_s:.0f} s ({len(collection.kept)}/{episodes} "
                            f"done); see the logs in {watch.logs}")
        if watch.progress is not None and now - last_print > 10.0:
            last_print = now
            watch.progress(f"eval: {len(collection.kept)}/{episodes} episodes ({now - watch.started:.0f} s)")


def _check_exits(processes: list[tuple[int, Any]], stopped: set[int], exited: dict[str, float], now: float) -> None:
    """EvalError when a process (of shard ``k``) not yet stopped has exited (a clean exit: after 10 s)."""
    for k, proc in processes:
        if proc.exitcode is None or k in stopped:
            continue
        # A clean exit may come just before its last reports arrive: give those a moment.
        exited.setdefault(proc.name, now)
        if proc.exitcode != 0 or now - exited[proc.name] > 10.0:
            raise EvalError(f"{proc.name} exited with code {proc.exitcode} before its episodes were done; "
                            f"last lines of {proc.log_path}:\n{proc.log_tail()}")


def _wait_for_detectors(session: Any, ids: list[str], detectors: list[Any], deadline: float) -> None:
    """Actors must not act before their detector serves (an empty first mask would change episodes)."""
    from protocol import keys

    waiting = {i for i, _ in zip(ids, detectors)}
    while waiting:
        for run_id in list(waiting):
            if list(session.liveliness().get(keys.liveliness(run_id, "detector", "*"), timeout=1.0)):
                waiting.discard(run_id)
        for proc in detectors:
            if proc.exitcode is not None:
                raise EvalError(f"{proc.name} exited with code {proc.exitcode}; last lines of "
                                f"{proc.log_path}:\n{proc.log_tail()}")
        if waiting and time.monotonic() > deadline:
            raise EvalError(f"detector service(s) for {sorted(waiting)} did not come up; see their logs")
        if waiting:
            time.sleep(0.2)


def evaluate(checkpoint: str, objects: str = "train", n_objects: int | None = None, mask_source: str | None = None,
             episodes: int = 100, deterministic: bool = False, actors: int = 2, overrides: list[str] | None = None,
             out_dir: str | None = None, timeout_s: float = 0.0, progress: Any = None, mask_sync: str = "block",
             detector_latency_ms: float | None = None, counted: Any = None) -> dict[str, Any]:
    """Evaluate a checkpoint -> the result dict (also written to ``<eval dir>/result.json``).

    ``mask_sync`` and ``detector_latency_ms``: the mask timing of every evaluation through
    the detector service (see :func:`eval_config`); the result's ``mask_timing`` records it
    with the mask age measured.
    """
    from deploy.report import summarize
    from protocol.config_loading import to_dict
    from protocol.policy import state_to_bytes

    if episodes < 1 or actors < 1:
        raise ConfigError(f"--episodes ({episodes}) and --actors ({actors}) must be at least 1")
    file, content, train = load_training(checkpoint)
    tag = f"{objects}-n{n_objects or 'trained'}-{mask_source or 'trained'}-{'det' if deterministic else 'sto'}-{episodes}"
    if mask_sync != "block":  # another timing, another evaluation
        tag += f"-{mask_sync}" + ("" if detector_latency_ms is None else f"{detector_latency_ms:g}ms")
    eval_dir = out_dir or str(run_dir_of(file) / "eval" / tag)
    config, notes, source, trained_source = eval_config(train, objects, n_objects, mask_source, deterministic, actors,
                                        list(overrides or []), eval_dir, mask_sync, detector_latency_ms)
    # Evaluation's actors act on the checkpoint themselves: no inference service runs for it.
    config = with_settings(config, {"run.id": f"{config.run.id}-eval-{uuid.uuid4().hex[:8]}",
                                    "actors.inference": "local"})
    from learner.checkpoint import load_policy

    policy, _ = load_policy(file)
    budget = timeout_s or 180.0 + 0.1 * episodes * config.env.max_steps / actors
    started = time.monotonic()
    found = run_episodes(config, state_to_bytes(policy), int(content["progress"]["version"]),
                         dict(content["architecture"]), episodes, budget, progress, counted)
    result = {
        "checkpoint": str(file), "train_run_id": train.get("run", {}).get("id", ""), "eval_run_id": config.run.id,
        "env_steps_trained": int(content["progress"]["env_steps"]), "policy_version": int(content["progress"]["version"]),
        "goal_mode": config.env.goal_mode, "trained_mask_source": trained_source,
        "objects": objects, "n_objects": config.env.n_objects, "mask_source": source,
        "detector_backend": config.detector.backend if config.uses_detector_service else "",
        "mask_sync": config.actors.mask_sync if config.env.goal_mode == "mask" else "",
        "mask_timing": mask_timing(config, found),
        "deterministic": deterministic, "actors": actors, "seconds": time.monotonic() - started,
        "eval_dir": eval_dir, "notes": notes, **summarize(found),
        "episode_list": [{"actor": e.actor_id, "env": e.env_id, "episode": e.episode, "seed": e.seed, "goal": e.goal,
                          "success": e.success, "touched": e.touched, "return": e.episode_return, "length": e.length}
                         for e in found],
    }
    Path(eval_dir).mkdir(parents=True, exist_ok=True)
    with open(os.path.join(eval_dir, "result.json"), "w") as f:
        json.dump(result, f, indent=1)
    with open(os.path.join(eval_dir, "eval_config.json"), "w") as f:
        json.dump(to_dict(config), f, indent=1)
    return result


def format_result(r: dict[str, Any]) -> str:
    def pct(block: dict[str, float]) -> str:
        return f"{block['rate']:.2f} [{block['ci_low']:.2f}, {block['ci_high']:.2f}]"

    lines = [f"checkpoint {r['checkpoint']} (v{r['policy_version']}, {r['env_steps_trained']} env steps trained)",
             f"goal {r['goal_mode']}; objects {r['objects']}, {r['n_objects']} on the table; masks {r['mask_source']}"
             + (f" via {r['detector_backend']} ({r['mask_sync']})" if r["detector_backend"] else "")
             + f"; {'mean' if r['deterministic'] else 'sampled'} actions; {r['episodes']} episodes in {r['seconds']:.0f} s"]
    if r.get("mask_timing"):
        from deploy.report import timing_text

        lines.append(f"mask timing: {timing_text(r)}")
    lines += [f"note: {n}" for n in r["notes"]]
    lines.append(f"{'goal':<14}{'n':>5}  {'both pads (95% CI)':<22}{'single pad (95% CI)':<22}{'return':>8}{'length':>8}")
    for name, block in [("all", r)] + list(r["per_goal"].items()):
        lines.append(f"{name:<14}{block['episodes']:>5}  {pct(block['success']):<22}{pct(block['touched']):<22}"
                     f"{block['episode_return']:>8.1f}{block['episode_length']:>8.1f}")
    d = r["detector"]
    if d["replies_judged"]:
        lines.append(f"detector boxes vs ground truth ({d['replies_judged']} replies): on goal {d['on_goal']:.2f}, "
                     f"on a distractor {d['on_distractor']:.2f}, missing {d['missing']:.2f}")
        lines.append(f"failures (no pad on goal): {d['failures']}; detector mostly on the goal (policy failed) "
                     f"{d['failures_detector_on_goal']}, detector mostly wrong {d['failures_detector_wrong']}")
    if d["mask_timeouts"]:
        lines.append(f"warning: {d['mask_timeouts']} mask requests timed out (episodes may not reproduce)")
    lines.append(f"results: {os.path.join(r['eval_dir'], 'result.json')}")
    return "\n".join(lines)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("checkpoint", help="checkpoint .pt file, a run directory or its checkpoints/ directory")
    parser.add_argument("--objects", choices=["train", "ood"], default="train", help="object set on the table")
    parser.add_argument("--n-objects", type=int, choices=[1, 2, 3, 4, 5], default=None,
                        help="objects on the table (default: as trained, at most the set's size)")
    parser.add_argument("--mask-source", choices=["gt", "detector"], default=None,
                        help="goal masks from ground truth or the detector (default: as trained)")
    parser.add_argument("--episodes", type=int, default=100, help="episodes to evaluate (default 100)")
    parser.add_argument("--mask-sync", choices=list(EVAL_MASK_SYNC), default="block",
                        help="mask timing through the detector service, the same for every policy whatever it "
                        "trained with: block (default: this frame's mask each step), latest, bounded "
                        "(actors.max_mask_age via --set)")
    parser.add_argument("--detector-latency-ms", type=float, default=None,
                        help="noisy oracle's latency per call for --mask-sync latest / bounded (120: G.DINO "
                        "Swin-T, 40: TensorRT)")
    parser.add_argument("--deterministic", action="store_true",
                        help="act with the policy mean and synchronous masks: a reproducible evaluation")
    parser.add_argument("--actors", type=int, default=2, help="actor processes (default 2)")
    parser.add_argument("--out", default=None, help="evaluation directory (default <run dir>/eval/<settings>)")
    parser.add_argument("--timeout-s", type=float, default=0.0, help="give up after this long (default: from the size)")
    parser.add_argument("--json", action="store_true", help="print the result as JSON")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override a setting of the evaluation's config (repeatable)")


def run(args: argparse.Namespace) -> int:
    from protocol.progress import bars_wanted, progress_bar

    logging.basicConfig(level="WARNING", format="%(asctime)s %(name)s %(message)s")
    os.environ.setdefault("MUJOCO_GL", "egl")
    try:
        with progress_bar("eval: episodes", args.episodes, bars_wanted(args.json)) as bar:
            # A bar on a terminal; else a line on stderr every 10 s (stdout stays the result's).
            said = None if bar.on else (lambda text: print(text, file=sys.stderr, flush=True))
            result = evaluate(args.checkpoint, args.objects, args.n_objects, args.mask_source, args.episodes,
                              args.deterministic, args.actors, args.overrides, args.out, args.timeout_s,
                              progress=said, mask_sync=args.mask_sync, detector_latency_ms=args.detector_latency_ms,
                              counted=bar.update)
    except EvalError as exc:
        print(f"gcrl eval: {exc}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps({k: v for k, v in result.items() if k != "episode_list"}, indent=1))
    else:
        print(format_result(result))
    return 0
