"""The names of the figures roles publish in their Stats and the learner writes to metrics.csv.

Whoever writes a figure and whoever reads it (the live view, the launcher's log line, the
report, the fault report, tests) use these constants, so a rename is one edit and a typo
is an ``AttributeError`` instead of a figure that silently reads 0. Names that carry a
variable part (an actor id, an error kind, a goal) are built by the functions below.

Values are the names on the wire and in ``metrics.csv``: changing one changes the files
a run writes, so readers of older runs must be changed with it.
"""

from __future__ import annotations

from protocol.messages import SERVICE_REFUSALS


class Role:
    """Figures every role's Stats carry (``protocol.role.RoleHarness``)."""

    LOOP_STALLS = "loop_stalls"  # times one of its loops went quiet for run.stall_warn_s
    BAD_MESSAGES = "bad_messages"  # malformed messages it ignored, every kind (per kind: bad_messages(kind))
    ZENOH_ROUTERS = "zenoh_routers"  # routers a client-mode session is connected to now (0: cut off)

    @staticmethod
    def bad_messages(kind: str) -> str:
        """Malformed ``kind`` messages ignored since start (``control``, ``weights``, ``ack``, ...):
        the one name of a bad-message count, whichever role counted it."""
        return f"{Role.BAD_MESSAGES}/{kind}"


class PPO:
    """What one PPO update measures (``learner.ppo.ppo_update``), CleanRL's namespacing."""

    POLICY_LOSS = "losses/policy_loss"
    VALUE_LOSS = "losses/value_loss"
    ENTROPY = "losses/entropy"
    APPROX_KL = "losses/approx_kl"
    CLIP_FRACTION = "losses/clip_fraction"
    RATIO_CLAMPED_FRACTION = "losses/ratio_clamped_fraction"
    GRAD_NORM = "losses/grad_norm"
    EXPLAINED_VARIANCE = "losses/explained_variance"
    TOTAL_LOSS = "losses/loss"  # written by the SB3 baseline only (gcrl's update logs the terms)
    LEARNING_RATE = "charts/learning_rate"
    CLIP_RANGE = "charts/clip_range"
    GRADIENT_STEPS = "charts/gradient_steps"
    SAMPLES = "charts/samples"
    LOG_STD_MEAN = "charts/log_std_mean"


class Learner:
    """The learner's Stats figures and metrics.csv columns (besides :class:`PPO`'s)."""

    UPDATE = "update"
    VERSION = "version"
    ENV_STEPS = "env_steps"
    WALL_S = "wall_s"
    COLLECT_STEPS_PER_S = "collect_steps_per_s"
    COLLECT_STEPS_PER_S_OVERALL = "collect_steps_per_s_overall"
    LEARN_STEPS_PER_S = "learn_steps_per_s"
    UPDATE_S = "update_s"
    LAG_MIN, LAG_MEAN, LAG_MAX = "lag_min", "lag_mean", "lag_max"
    SAMPLES_DROPPED_STALE = "samples_dropped_stale"
    CHUNKS_IN_BATCH = "chunks_in_batch"
    # chunk accounting (summed over learner processes by benchmarks/reliability/faults.py)
    CHUNKS_RECEIVED = "chunks_received"  # taken in, duplicates excluded
    CHUNKS_RESENT = "chunks_resent"  # of those, resent by an actor after an earlier learner had taken them in
    CHUNKS_DUPLICATE = "chunks_duplicate"  # already trained on (or taken in) once: dropped, acknowledged as done
    CHUNKS_FOR_ANOTHER_LEARNER = "chunks_for_another_learner"  # addressed to an earlier learner: the actor resends
    CHUNKS_PAST_A_GAP = "chunks_past_a_gap"  # came after chunks lost on the way: dropped, the actor resends from the gap
    ACTOR_IDS_SHARED = "actor_ids_shared"  # chunks from a replaced process of an actor id: two run with one --id
    CHUNKS_REJECTED = "chunks_rejected"
    CHUNKS_USED = "chunks_used"
    CHUNKS_DROPPED = "chunks_dropped"  # every sample too old for max_policy_lag
    CHUNKS_WAITING = "chunks_waiting"  # taken in, not yet trained on (the batch being gathered)
    STEPS_RECEIVED = "steps_received"
    # what it is doing now (learner.update_progress): Stats only, not metrics.csv
    PHASES = ("collecting", "updating", "checkpointing")  # PHASE is the index in this
    PHASE = "phase"
    SAMPLES_IN_HAND, SAMPLES_NEEDED = "progress/samples_in_hand", "progress/samples_needed"
    UPDATE_EPOCH, UPDATE_EPOCHS = "progress/epoch", "progress/epochs"
    UPDATE_MINIBATCH, UPDATE_MINIBATCHES = "progress/minibatch", "progress/minibatches"
    UPDATE_FRACTION = "progress/update_fraction"  # of the update's gradient steps done
    UPDATE_ELAPSED_S = "progress/update_elapsed_s"
    UPDATE_LEFT_S = "progress/update_left_s"  # at the pace of its minibatches so far; -1: not known yet
    # chunk figures (learner.metrics.chunk_figures)
    MASK_AGE_MEAN, MASK_AGE_MAX = "mask_age_mean", "mask_age_max"
    DETECTOR_LATENCY_MS = "detector_latency_ms"
    ACTOR_STEPS_PER_S = "actor_steps_per_s"

    @staticmethod
    def per_actor(name: str, actor_id: int) -> str:
        return f"{name}/actor{actor_id}"

    @staticmethod
    def rejected(reason: str) -> str:
        return f"chunks_rejected/{reason}"


class Episodes:
    """Episode figures (``learner.metrics.episode_figures``); ``RECENT`` prefixes the last 100."""

    RECENT = "recent_"
    EPISODES = "episodes"
    RETURN = "episode_return"
    LENGTH = "episode_length"
    SUCCESS_RATE = "success_rate"
    TOUCHED_RATE = "touched_rate"
    RECENT_SUCCESS_RATE = "recent_success_rate"
    RECENT_TOUCHED_RATE = "recent_touched_rate"
    RECENT_RETURN = "recent_episode_return"
    RECENT_LENGTH = "recent_episode_length"

    @staticmethod
    def success_by_goal(goal: str, prefix: str = "") -> str:
        return f"{prefix}success_rate/{goal}"


class Detector:
    """The detector service's Stats figures (``detector_service.service.ServiceStats``)."""

    REQUESTS_PER_S = "requests_per_s"
    SERVED = "served"
    BATCHES = "batches"
    BATCH_MEAN = "batch_mean"
    QUEUE_DEPTH = "queue_depth"
    LATENCY_P50_MS, LATENCY_P95_MS, LATENCY_P99_MS = "latency_p50_ms", "latency_p95_ms", "latency_p99_ms"
    ERROR_KINDS = SERVICE_REFUSALS  # the service's refusal kinds (protocol.messages), one figure each
    ERRORS = "errors"  # the sum over ERROR_KINDS in the interval

    @staticmethod
    def batch_hist(label: str) -> str:
        """Batches in the interval whose size falls in the bucket ``label`` ('1', '2_3', '64_up')."""
        return f"batch_hist_{label}"

    @staticmethod
    def latency(q: int) -> str:
        return f"latency_p{q}_ms"

    @staticmethod
    def errors(kind: str) -> str:
        """Refusals of one kind in the last interval; ``total_`` + this name: since start."""
        return f"errors_{kind}"

    @staticmethod
    def total(name: str) -> str:
        return f"total_{name}"


class Inference:
    """The inference service's Stats figures (``inference_service.service``), per stats interval
    except the totals and the version."""

    REQUESTS_PER_S = "requests_per_s"
    OBSERVATIONS_PER_S = "observations_per_s"
    FORWARDS = "forwards"
    BATCH_REQUESTS_MEAN = "batch_requests_mean"  # requests answered by one forward (actors sharing it)
    BATCH_OBSERVATIONS_MEAN = "batch_observations_mean"
    FORWARD_MS_MEAN = "forward_ms_mean"
    LATENCY_P50_MS, LATENCY_P95_MS = "latency_p50_ms", "latency_p95_ms"  # arrival to answer, in the service
    POLICY_VERSION = "policy_version"
    ERRORS = "errors"  # refused requests in the interval ('bad_request', 'shutdown')
    SERVED_TOTAL = "total_served"


class Router:
    """The router's Stats figures (``deploy.router.Router``)."""

    SESSIONS = "sessions_connected"
    ROUTERS = "routers_connected"  # other routers among them


class Actor:
    """An actor's Stats figures (``actors.process`` and ``actors.learner_link``)."""

    STEPS = "steps"
    EPISODES = "episodes"
    STEPS_PER_S = "steps_per_s"
    SUCCESS_RATE = "success_rate"
    PAUSED_S = "paused_s"
    POLICY_VERSION = "policy_version"
    MASK_ERRORS = "mask_errors"  # requests that brought no mask, every kind (per kind: mask_error)
    CHUNKS_SENT = "chunks_sent"  # new chunks (resends not counted)
    CHUNKS_ACKED = "chunks_acked"  # taken in by the current learner (flow control)
    CHUNKS_UNACKNOWLEDGED = "chunks_unacknowledged"
    CHUNKS_HELD = "chunks_held"  # sent, not yet trained on: kept for a resend
    CHUNKS_HELD_BOUND = "chunks_held_bound"  # it pauses holding this many (its share of two batches)
    CHUNKS_RESENT = "chunks_resent"
    CHUNKS_WRITTEN_OFF = "chunks_written_off"  # given up untrained (more held than the cap): lost
    CHUNKS_DONE = "chunks_done"  # forgotten: the learner trained on them, or judged them stale or duplicate
    LEARNER_RESTARTS = "learner_restarts"
    WEIGHTS_CAUGHT_UP = "weights_caught_up"
    DETECTORS_ALIVE = "detectors_alive"
    # masks (actors.masks): replies, and every request that brought none, counted once by kind
    MASK_REPLIES = "mask_replies"
    MASK_TIMEOUTS = "mask_timeouts"  # the 'timeout' kind alone
    MASK_WAITS = "mask_waits"  # steps that waited for a mask (actors.mask_sync)
    DETECTOR_LATENCY_MS = "detector_latency_ms"  # mean over its replies
    MASK_ERROR_PREFIX = "mask_error/"
    # policy answers from the inference service (actors.inference = "service"; actors.policy_client)
    INFERENCE_ANSWERS = "inference_answers"
    INFERENCE_RETRIES = "inference_retries"  # asks that brought no answer (timed out, no service) and were asked again
    # a step's wait for its actions: the local forward's wall time, or the request -> answer round trip
    INFERENCE_LATENCY_P50_MS, INFERENCE_LATENCY_P95_MS = "inference_latency_p50_ms", "inference_latency_p95_ms"
    INFERENCE_SERVICES_ALIVE = "inference_services_alive"
    CPU_MAIN_REST_S = "cpu/main_rest_s"  # the loop's own bookkeeping
    CPU_OTHER_THREADS_S = "cpu/other_threads_s"

    @staticmethod
    def mask_error(kind: str) -> str:
        return f"{Actor.MASK_ERROR_PREFIX}{kind}"

    @staticmethod
    def mask_fusion(outcome: str) -> str:
        """How often the fused tracker took each source (``actors.masks.fusion``)."""
        return f"mask_fusion_{outcome}"

    @staticmethod
    def cpu(part: str) -> str:
        """CPU seconds since start spent in one part of the loop (env, policy, masks, ...)."""
        return f"cpu/{part}_s"
