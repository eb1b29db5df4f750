"""Every Zenoh key expression of a run, built in one place.

Each key starts with the run id, so two runs sharing a network never hear each other.
"""

from __future__ import annotations

from protocol.config_loading import ConfigError

_FORBIDDEN = set("/*$?#@ ")


def _check_id(run_id: str) -> str:
    if not run_id or set(run_id) & _FORBIDDEN:
        raise ConfigError(f"run id {run_id!r} must be non-empty and contain none of '/*$?#@ '")
    return run_id


def mask_requests(run_id: str, replica: str = "*") -> str:
    """Queryable of the detector service named ``replica`` (its liveliness name); ``*``: any of them."""
    return f"{_check_id(run_id)}/detector/mask/{replica}"


def trajectories(run_id: str, actor_id: int | str = "*") -> str:
    return f"{_check_id(run_id)}/trajectory/{actor_id}"


def chunk_acks(run_id: str, actor_id: int | str = "*") -> str:
    return f"{_check_id(run_id)}/ack/{actor_id}"


def weights(run_id: str) -> str:
    return f"{_check_id(run_id)}/weights"


def latest_weights(run_id: str) -> str:
    """Queryable of the learner: the newest weights, for actors that start late."""
    return f"{_check_id(run_id)}/weights/latest"


def newer_weights(run_id: str, learner_id: str, version: int) -> str:
    """Selector on :func:`latest_weights` that the learner answers only when it holds weights
    newer than ``version`` (or is another learner process than ``learner_id``)."""
    return f"{latest_weights(run_id)}?learner={learner_id};after={int(version)}"


def stats(run_id: str, role: str = "*", name: str = "*") -> str:
    return f"{_check_id(run_id)}/stats/{role}/{name}"


def liveliness(run_id: str, role: str = "*", name: str = "*") -> str:
    return f"{_check_id(run_id)}/alive/{role}/{name}"


def control(run_id: str) -> str:
    return f"{_check_id(run_id)}/control"


def parse_liveliness(key: str) -> tuple[str, str]:
    """``run/alive/role/name`` -> (role, name)."""
    parts = str(key).split("/")
    if len(parts) < 4 or parts[1] != "alive":
        raise ValueError(f"{key!r} is not a liveliness key")
    return parts[2], parts[3]


def episodes(run_id: str, actor_id: int | str = "*") -> str:
    """Every finished episode's summary, published by its actor."""
    return f"{_check_id(run_id)}/episodes/{actor_id}"


def inference_requests(run_id: str, replica: str = "*") -> str:
    """Queryable of the inference service named ``replica`` (its liveliness name); ``*``: any of them."""
    return f"{_check_id(run_id)}/inference/act/{replica}"
