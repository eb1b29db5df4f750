"""Learner checkpoints: what ``--resume`` continues from and what ``gcrl eval`` loads.

Format (format_version 1): one ``torch.save`` file holding a plain dict, loadable with
``torch.load(path, weights_only=True)``:

- ``format``: ``"gcrl-learner-checkpoint"``, ``format_version``: 1
- ``policy``: the policy's ``state_dict`` (CPU tensors, as in ``PolicyWeights.state``)
- ``obs_shapes``: ``{key: [dims]}``, ``action_dim``: int, ``architecture``: the
  policy's ``architecture`` dict (hidden, vector_features, ...): enough to rebuild the
  network without the env (:func:`load_policy`)
- ``optimizer``: the Adam ``state_dict``
- ``progress``: ``version`` (policy version of these weights), ``updates``,
  ``env_steps`` (environment steps trained on), ``wall_s`` (seconds trained, over every
  launch; absent before December 2026, read as 0), ``saved_unix_s``
- ``config``: the run's whole ``SystemConfig`` as a dict (``protocol.config_loading.to_dict``)
- ``chunks_done``: ``{actor id (str): {"sender": sender_id, "through": sequence}}``: every
  chunk of that actor process up to ``through`` was trained on (or judged stale or a
  duplicate) by these weights' learner, so a resumed learner drops those when an actor
  resends them (``learner/intake.py``); absent before January 2027, read as empty

Files live in ``<run_dir>/checkpoints/``: ``ckpt_<version, 8 digits>.pt`` (the newest
few are kept) and ``latest.pt``, the same content as the newest. Each is written to a
temporary name and renamed, so a crash never leaves a half-written checkpoint.
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

import torch

FORMAT = "gcrl-learner-checkpoint"
FORMAT_VERSION = 1
LATEST = "latest.pt"
KEEP = 3


def checkpoint_dir(run_dir: str | Path) -> Path:
    return Path(run_dir) / "checkpoints"


def save_checkpoint(
    run_dir: str | Path,
    policy: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    progress: dict[str, Any],
    config: dict[str, Any],
    chunks_done: dict[str, dict[str, Any]] | None = None,
) -> Path:
    """Write ``ckpt_<version>.pt`` and ``latest.pt``; returns the numbered file's path."""
    folder = checkpoint_dir(run_dir)
    folder.mkdir(parents=True, exist_ok=True)
    content = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "policy": {k: v.detach().cpu() for k, v in policy.state_dict().items()},
        "obs_shapes": {k: list(v) for k, v in policy.obs_shapes.items()},
        "action_dim": int(policy.architecture["action_dim"]),
        "architecture": dict(policy.architecture),
        "optimizer": optimizer.state_dict(),
        "progress": {**{k: float(v) if isinstance(v, float) else int(v) for k, v in progress.items()},
                     "saved_unix_s": time.time()},
        "config": config,
        "chunks_done": chunks_done or {},
    }
    numbered = folder / f"ckpt_{int(progress['version']):08d}.pt"
    for target in (numbered, folder / LATEST):
        temporary = target.with_suffix(".tmp")
        torch.save(content, temporary)
        os.replace(temporary, target)
    for old in sorted(folder.glob("ckpt_*.pt"))[:-KEEP]:
        old.unlink(missing_ok=True)
    return numbered


def find_checkpoint(path: str | Path) -> Path:
    """A checkpoint file, or a run dir / checkpoints dir -> its ``latest.pt`` (else its newest ``ckpt_*.pt``)."""
    path = Path(path)
    if path.is_file():
        return path
    for candidate in (path / LATEST, checkpoint_dir(path) / LATEST):
        if candidate.is_file():
            return candidate
    # Killed between writing ckpt_<version>.pt and latest.pt: the numbered file is whole.
    for folder in (path, checkpoint_dir(path)):
        numbered = sorted(folder.glob("ckpt_*.pt")) if folder.is_dir() else []
        if numbered:
            return numbered[-1]
    raise FileNotFoundError(
        f"no checkpoint at {str(path)!r}: give a .pt file, a run directory or its checkpoints/ "
        f"directory holding {LATEST} (the learner writes one at every interval and at exit)"
    )


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Read and check a checkpoint (file or run directory) -> its dict."""
    file = find_checkpoint(path)
    content = torch.load(file, map_location=map_location, weights_only=True)
    if not isinstance(content, dict) or content.get("format") != FORMAT:
        raise ValueError(f"{str(file)!r} is not a gcrl learner checkpoint")
    if content.get("format_version") != FORMAT_VERSION:
        raise ValueError(
            f"{str(file)!r} has checkpoint format_version {content.get('format_version')}, "
            f"this code reads {FORMAT_VERSION}"
        )
    return content


def load_policy(path: str | Path, device: str | torch.device = "cpu") -> tuple[torch.nn.Module, dict[str, Any]]:
    """Rebuild the policy a checkpoint holds (no env or config needed) -> (policy, checkpoint)."""
    from protocol.policy import GoalConditionedPolicy, activation_name

    content = load_checkpoint(path)
    arch = content["architecture"]
    policy = GoalConditionedPolicy(
        {k: tuple(v) for k, v in content["obs_shapes"].items()}, content["action_dim"],
        hidden=arch["hidden"], vector_features=arch["vector_features"],
        image_features=arch["image_features"], activation=activation_name(arch),
        cnn_channels=arch.get("cnn_channels", 32),  # checkpoints from before the setting: the paper's 32
    )
    policy.load_state_dict(content["policy"])
    return policy.to(device).eval(), content
