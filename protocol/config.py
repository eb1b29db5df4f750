"""The system's config schema: one typed section per role, shared by every process (loader: ``protocol.config_loading``).

A run is configured by one TOML file (see ``deploy/configs/``) whose tables are the
sections below; every process of the run loads the same file, so the actors, the
detector and the learner always agree. ``gcrl config`` prints every key with its help.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Literal

from protocol.config_loading import ConfigError, check_settings, setting
from protocol.messages import SERVICE_REFUSALS

TRAIN_OBJECTS = ("apple", "block", "donut", "flask", "rubber_duck")
OOD_OBJECTS = ("banana", "alarm_clock", "cup")
ALL_OBJECTS = TRAIN_OBJECTS + OOD_OBJECTS
DEFAULT_PROMPTS = {name: name.replace("_", " ") for name in ALL_OBJECTS}

GoalMode = Literal["onehot", "image", "mask"]
MaskSource = Literal["gt", "external"]
MaskStyle = Literal["bbox", "paper_code"]
GtBoxFit = Literal["corners", "outline"]
GoalImageFraming = Literal["table", "object"]
Control = Literal["joint_velocity", "ee_delta"]


def resolve_objects(objects: str | list[str]) -> tuple[str, ...]:
    """``"train"``, ``"ood"``, ``"all"`` or a list of object names -> the names."""
    if isinstance(objects, str):
        sets = {"train": TRAIN_OBJECTS, "ood": OOD_OBJECTS, "all": ALL_OBJECTS}
        if objects not in sets:
            raise ConfigError(
                f"objects = {objects!r} is not an object set; use 'train', 'ood', 'all' "
                f"or a list of names from {', '.join(ALL_OBJECTS)}"
            )
        return sets[objects]
    unknown = [o for o in objects if o not in ALL_OBJECTS]
    if unknown or not objects:
        raise ConfigError(
            f"unknown object(s) {unknown or objects!r}; valid names: {', '.join(ALL_OBJECTS)}"
        )
    if len(set(objects)) != len(objects):
        raise ConfigError(f"objects {objects!r} names an object twice")
    return tuple(objects)


@dataclass(frozen=True)
class BackendSpec:
    """A detector backend, defined in this one place: its name, the ``detector.*`` settings it
    reads, what it needs and where its factory is.

    ``protocol`` may not import ``detector_service``, so the factory is named, not held:
    ``"module:attribute"``, a callable taking the :class:`DetectorConfig` and returning the
    backend, imported by ``detector_service.backends.build_backend`` only when the backend is
    chosen (torch and transformers are heavy). The settings' checks are declared on
    :class:`DetectorConfig`'s fields; ``detector.backend``'s choices are this table, and
    ``gcrl config`` names the backends that read each setting. A new backend is one row here
    (or :func:`declare_backend` from a plugin) plus its module."""

    name: str
    factory: str  # "module:attribute"
    settings: tuple[str, ...]  # the DetectorConfig fields it reads
    needs_ground_truth: bool  # reads MaskRequest.gt_boxes / gt_labels (the oracles)
    needs_frame: bool  # reads pixels: actors send the detector_size frame, not the small one
    exact: bool = False  # answers ground truth as it is: its masks are GT masks


_BOX_CHOICE = ("box_threshold", "box_select", "max_box_area_frac")  # detector_service.backends.select_boxes
_LOCAL_MODEL = ("model_dir", "device", "half_precision")  # detector_service.backends.transformers_common
_ERROR_MODEL = ("miss_prob", "confusion_prob_per_distractor", "edge_miss_prob", "similar_confusion_prob",
                "finger_box_prob", "jitter_frac", "latency_ms", "latency_per_image_ms", "seed")
DETECTOR_BACKENDS: dict[str, BackendSpec] = {spec.name: spec for spec in (
    BackendSpec("oracle", "detector_service.backends.oracle:build_oracle", (),
                needs_ground_truth=True, needs_frame=False, exact=True),
    BackendSpec("noisy_oracle", "detector_service.backends.noisy_oracle:build_noisy_oracle", _ERROR_MODEL + _BOX_CHOICE,
                needs_ground_truth=True, needs_frame=False),
    BackendSpec("grounding_dino", "detector_service.backends.grounding_dino:build_grounding_dino",
                _LOCAL_MODEL + _BOX_CHOICE + ("text_threshold",), needs_ground_truth=False, needs_frame=True),
    BackendSpec("owlvit", "detector_service.backends.owlvit:build_owlvit", _LOCAL_MODEL + _BOX_CHOICE,
                needs_ground_truth=False, needs_frame=True),
    BackendSpec("refusing", "detector_service.backends.refusing:build_refusing",  # fault injection
                ("refuse_kind", "refuse_prob", "seed"), needs_ground_truth=True, needs_frame=False),
)}
GOAL_CONDITIONS = ("onehot", "image", "gt_mask", "detector_mask")
# What `gcrl eval --mask-source` calls the masks a goal condition trained on ('none': no mask).
_TRAINED_MASKS = {"gt_mask": "gt", "detector_mask": "detector"}


def declare_backend(spec: BackendSpec) -> None:
    """Add a backend (a plugin's) to the table, so configs may name it; its spec is checked first."""
    check_backend_spec(spec)
    DETECTOR_BACKENDS[spec.name] = spec


def check_backend_spec(spec: BackendSpec) -> None:
    """Raise ConfigError when a spec names its factory other than 'module:attribute' or reads a
    setting :class:`DetectorConfig` does not have."""
    module, _, attribute = spec.factory.partition(":")
    if not spec.name or not module or not attribute:
        raise ConfigError(f"backend {spec.name!r}: factory {spec.factory!r} must name 'module:attribute'")
    known = {f.name for f in dataclasses.fields(DetectorConfig)}
    unknown = [name for name in spec.settings if name not in known]
    if unknown:
        raise ConfigError(f"backend {spec.name!r} reads settings detector.{{{', '.join(unknown)}}} that "
                          "DetectorConfig does not have; declare them there (with their checks) first")


def backends_reading(setting_name: str) -> list[str]:
    """The backends whose spec says they read ``detector.<setting_name>``."""
    return [name for name, spec in DETECTOR_BACKENDS.items() if setting_name in spec.settings]


def goal_condition(goal_mode: str, mask_sync: str, backend: str) -> str:
    """What conditions the policy: 'onehot', 'image', 'gt_mask' or 'detector_mask'.

    A mask is a GT mask when the actor draws it from the simulator (mask_sync 'gt_local') or
    an exact backend (the oracle) answers; any other backend's masks are detector masks."""
    if goal_mode != "mask":
        return goal_mode
    spec = DETECTOR_BACKENDS.get(backend)
    return "gt_mask" if mask_sync == "gt_local" or (spec is not None and spec.exact) else "detector_mask"


def trained_masks(condition: str) -> str:
    """'gt', 'detector' or 'none' (one-hot / goal image): the masks a policy of this goal
    condition trained on, as ``gcrl eval --mask-source`` and the report name them."""
    return _TRAINED_MASKS.get(condition, "none")


def device_setting(default: str, help: str) -> Any:
    """A setting naming where a role computes: 'auto', 'cpu', 'cuda' or 'cuda:N'."""
    return setting(default, help, pattern=r"auto|cpu|cuda(:\d+)?", pattern_means="a device",
                   fix="use 'auto', 'cpu', 'cuda' or 'cuda:N'")


class Section:
    """A config section: its values are checked on every construction (``dataclasses.replace`` too).

    Sections are frozen: a config once built is not changed in place, where no check would
    see the change; ``protocol.config_loading.with_settings`` derives a changed one."""

    def __post_init__(self) -> None:
        check_settings(self)


@dataclass(frozen=True)
class EnvConfig(Section):
    """The env (``id``) and its settings: the built-in reach-and-grasp task's (``actors.sim``),
    which an env of one's own reads as far as it has them."""

    id: str = setting(
        "actors.sim:gcrl/ReachGrasp-v0", "The env, a gymnasium id: 'module:Namespace/Name-v0' (the module is "
        "imported first, in every process that builds the env, and registers the id; its entry point gets "
        "config=this section). The default is the built-in reach-and-grasp task. What the system reads of "
        "the env (observation keys, info keys, methods) is checked as it is built: docs/ARCHITECTURE.md, "
        "'Env', and actors/env_factory.py."
    )
    objects: str | list[str] = setting(
        "train", "Object set the goal and distractors are drawn from: 'train', 'ood', 'all' or a list of names."
    )
    n_objects: int = setting(5, "Objects on the table each episode (1 to 5); the goal is always one of them.", ge=1, le=5)
    goal_mode: GoalMode = setting("mask", "How the goal is given to the policy: 'onehot', 'image' or 'mask'.")
    goal_image_framing: GoalImageFraming = setting(
        "table", "goal_mode 'image': 'table' (the object alone on the table, about half the picture) or 'object' "
        "(the same picture cropped to the object, so its colours fill every pixel the camera image is stacked with)."
    )
    mask_source: MaskSource = setting(
        "gt", "Where goal masks come from: 'gt' (simulator boxes) or 'external' (set_goal_mask, e.g. the detector). "
        "In a run's config (goal_mode 'mask') it is derived from actors.mask_sync: 'gt' for 'gt_local', else "
        "'external' (SystemConfig.derived_mask_source), whatever is written here."
    )
    mask_style: MaskStyle = setting(
        "bbox", "GT mask shape: 'bbox' (projected bounding box, the paper) or 'paper_code' (the original code's square)."
    )
    gt_box_fit: GtBoxFit = setting(
        "corners", "What a ground-truth box (GT masks, the oracle detectors' answers) is fitted to: 'corners', "
        "the image of the object's 3D bounding box (its eight corners), or 'outline', the image of the object "
        "itself, as a detector boxes it (tighter up close: a hand's width from a round object, the corners' box "
        "fills the view)."
    )
    gt_mask_delay_steps: int = setting(
        0, "Ground-truth masks (mask_source 'gt', mask_style 'bbox') as a detector this many steps late gives "
        "them with actors.mask_tracking = 'pose': each box is shown from this many steps after its frame, "
        "carried with the camera's pose until the next (1 to 2x this old; info['mask_age'] says). 0: the "
        "current frame's box. actors/sim/late_masks.py.", ge=0,
    )
    gt_mask_late_tracking: Literal["pose", "off"] = setting(
        "pose", "How a late ground-truth box (gt_mask_delay_steps > 0) is shown between arrivals, as "
        "actors.mask_tracking would show a detector's: 'pose', carried with the camera's pose; 'off', held "
        "where it was in its own frame's pixels until the next arrives."
    )
    gt_box_jitter_frac: float = setting(
        0.0, "Ground-truth masks (mask_style 'bbox'): every step each edge of the goal box moves by normal noise "
        "of this fraction of the box's side, a detector's imprecision. 0: exact.", ge=0,
    )
    image_size: int = setting(224, "Side of the square wrist-camera image and goal mask/image given to the policy.", ge=1)
    detector_size: int = setting(800, "Side of the frame sent to the detector and of the ground-truth boxes in info.", ge=1)
    detector_frame: bool = setting(False, "Render the detector-resolution frame into info['detector_frame'] every step.")
    cull_out_of_view: bool = setting(
        True, "Leave the geoms outside a camera's view out of its frames' scenes: the same pixels, and at 48 px "
        "about 0.4 of the render's CPU on a software renderer (actors/sim/view_culling.py). False draws every geom."
    )
    camera: bool = setting(
        True, "Render the wrist camera into obs['rgb'] each step; False leaves it black (state-only experts, physics benchmarks)."
    )
    control: Control = setting(
        "joint_velocity", "'joint_velocity' (the paper: 7 joint velocity targets) or 'ee_delta' (xyz + gripper, IK)."
    )
    ee_step_m: float = setting(
        0.02, "ee_delta control: pinch-point displacement (m) per step at full action (|a| = 1).", gt=0
    )
    control_period_s: float = setting(0.024, "Seconds of simulated time per env step.", gt=0)
    substeps: int = setting(12, "Physics steps per env step (timestep = control_period_s / substeps).", ge=1)
    max_steps: int = setting(250, "Steps before an episode is truncated.", ge=1)
    touch_reward: float = setting(
        1.0, "Reward per step while a pad touches the goal (the original code's '+1', read as a touch bonus). "
        "A grasp ends the episode, so at gamma 0.99 a policy that keeps touching for 1 a step gains more than "
        "the grasp's 10: lower it (0.1 in cpu_joint.toml) when such hovering replaces grasping."
    )
    proprio_time: bool = setting(True, "Append the episode time (fraction of max_steps) to proprioception.")
    prompts: dict[str, str] = setting({}, "Prompt per object name, overriding the default (the name, spaces for '_').")
    layout_offset_m: float = setting(0.10, "Half-range of the random common xy offset of the object slots (m).", ge=0)
    robot_assets_dir: str = setting(
        "", "Directory holding MuJoCo Menagerie's universal_robots_ur10e and robotiq_2f85; empty uses the built-in model."
    )

    def __post_init__(self) -> None:
        super().__post_init__()
        names = resolve_objects(self.objects)  # the ranges of single values: declared on the fields
        if self.n_objects > len(names):
            raise ConfigError(
                f"n_objects = {self.n_objects} but the object set has only {len(names)} objects "
                f"({', '.join(names)}); lower n_objects or widen objects"
            )
        unknown = [k for k in self.prompts if k not in DEFAULT_PROMPTS]
        if unknown:
            raise ConfigError(f"prompts name unknown objects {unknown}; valid: {', '.join(ALL_OBJECTS)}")
        if (self.gt_mask_delay_steps or self.gt_box_jitter_frac) and self.mask_style != "bbox":
            raise ConfigError(
                f"gt_mask_delay_steps / gt_box_jitter_frac move a box, but mask_style = {self.mask_style!r} "
                "draws a square on the object's centre; set mask_style = 'bbox' or both to 0"
            )

    def prompt_for(self, name: str) -> str:
        return self.prompts.get(name, DEFAULT_PROMPTS[name])


@dataclass(frozen=True)
class ZenohConfig(Section):
    """How a process joins the Zenoh network."""

    mode: Literal["peer", "client", "router"] = setting("peer", "Zenoh session mode.")
    connect: list[str] = setting([], "Endpoints to connect to, e.g. ['tcp/10.0.0.5:7447']; empty: the launcher's hub.")
    listen: list[str] = setting(
        ["tcp/127.0.0.1:0"], "Endpoints to listen on; the default accepts only local peers on a free port."
    )
    multicast_scouting: bool = setting(False, "Discover peers by UDP multicast (off: never reaches other machines).")
    gossip_scouting: bool = setting(True, "Learn about peers from the ones already connected (stays on known links).")
    hub_port: int = setting(0, "Port of the launcher's loopback hub; 0 picks a free one at launch.", ge=0, le=65535)
    lease_s: float = setting(10.0, "Seconds after which a silent peer is declared gone.", gt=0)
    router_wait_s: float = setting(
        120.0, "Client mode: how long opening the session keeps trying to reach a router at zenoh.connect "
        "(one that is still starting, or whose name is not yet resolvable) before the process gives up "
        "with exit status 2; 0: one try. Zenoh's own default for a client is one try.", ge=0,
    )
    exit_without_router_s: float = setting(
        0.0, "Client mode: exit with status 2 (for a supervisor - Kubernetes, compose, systemd, the launcher - "
        "to start it afresh) after this long without a router while the router's endpoint accepts "
        "connections, i.e. a Zenoh client that did not reconnect by itself; 0: never exit, only say so "
        "every 30 s.", ge=0,
    )
    shared_memory: bool = setting(
        False, "Let Zenoh pass large messages between processes of one host through shared memory. Off: "
        "every process that dies leaves its 16 MiB segments mapped, and two descriptors open, in each process "
        "that read from it (Zenoh 1.10; benchmarks/reliability/soak.py saw actors grow 18 MB at every learner restart). "
        "On: about 2% more env steps per CPU on one host (the median of 7 paired runs); deploy/configs/cpu_learn.toml turns it on "
        "(results/README.md section 22).",
    )
    shm_pool_mib: int = setting(0, "With shared_memory: the pool size in MiB (0: Zenoh's default, 16).", ge=0)
    user: str = setting("", "User name for Zenoh user/password authentication (empty: no auth).")
    password: str = setting(
        "", "Password for Zenoh user/password authentication. Better not set here nor with --set (both end up "
        "in files or process listings): use password_file, or the GCRL_ZENOH_PASSWORD environment variable."
    )
    password_file: str = setting(
        "", "File holding the password (its first line), e.g. a mounted Kubernetes or compose secret; read "
        "when the session opens. Used when password is empty; GCRL_ZENOH_PASSWORD when both are."
    )
    tls_root_ca: str = setting("", "Root CA certificate file for TLS endpoints (tls/host:port).")
    tls_cert: str = setting("", "This process's TLS certificate file (listen side).")
    tls_key: str = setting("", "This process's TLS private key file (listen side).")
    auth_dictionary_file: str = setting(
        "", "Router side of user/password auth: file of 'user:password' lines it accepts (empty: none checked)."
    )
    tls_verify_name: bool = setting(
        True, "Check that the TLS certificate of the endpoint connected to names its host (or IP)."
    )
    tls_mutual: bool = setting(
        False, "Mutual TLS: also present tls_cert / tls_key when connecting, and require it of others."
    )


@dataclass(frozen=True)
class RunConfig(Section):
    """Run identity, budget and where its files go."""

    id: str = setting(
        "local", "Run id: prefixes every Zenoh key, so two runs on one network never hear each other.",
        pattern=r"[^/*$?#@ ]+", pattern_means="a run id", fix="it must be non-empty and free of '/', '*', '$', '?', "
        "'#', '@' and spaces (it is part of every Zenoh key)",
    )
    dir: str = setting("", "Run directory; empty means runs/<id>.")
    seed: int = setting(0, "Base seed; each env's seed derives from it, its actor id and env index.", ge=0)
    total_steps: int = setting(200_000, "Stop after this many environment steps have been trained on.", ge=1)
    time_budget_s: float = setting(
        0.0, "Stop after this many seconds of wall-clock time, counted over the run's launches "
        "(a resumed run goes on with what is left; 0: no limit).", ge=0
    )
    finish_eval_episodes: int = setting(
        0, "After a run that reached its budget, gcrl launch evaluates the final policy in and out of "
        "distribution with this many episodes each and writes one archived grasp as grasp.mp4 and grasp.png "
        "(deploy/finish.py); 0: neither.", ge=0
    )
    log_level: str = setting("INFO", "Logging level of every process.")
    stall_warn_s: float = setting(
        30.0, "A role's loop that has not come round for this long logs its stack and reports "
        "'stalled' in its stats (again every as long while it lasts); 0: never.", ge=0
    )
    restart_stalled_after_s: float = setting(
        300.0, "The launcher kills, to restart, a live process held this long in one call: its own stall report "
        "(run.stall_warn_s) or no stats at all (then SIGUSR1 dumps its stacks to its log); 0: only say so.", ge=0
    )


@dataclass(frozen=True)
class ActorsConfig(Section):
    """Simulation actors."""

    count: int = setting(2, "Actor processes to launch.", ge=1)
    envs_per_actor: int = setting(1, "Environments each actor process steps in turn.", ge=1)
    pin_cpu: bool = setting(
        False, "Pin actor i to one CPU, the (i mod n)-th of the n its process may run on (Linux), so that the "
        "scheduler does not move it between cores and its caches stay warm; its Zenoh threads and the other "
        "processes stay free. For hosts with about as many cores as actors.",
    )
    device: str = device_setting(
        "cpu", "Where each actor runs its policy's forward: 'cpu' (one torch thread), 'cuda' / 'cuda:N', or "
        "'auto' (CUDA when present). At 224 px the paper's network is most of an actor's CPU (docs/scaling.md); "
        "on a GPU every actor holds a CUDA context of its own.",
    )
    chunk_steps: int = setting(128, "Steps per env in each trajectory chunk sent to the learner.", ge=1)
    stats_interval_s: float = setting(2.0, "Seconds between published stats.", gt=0)
    mask_sync: Literal["latest", "block", "bounded", "gt_local"] = setting(
        "latest",
        "'latest': act on the newest mask (async); 'block': wait for this frame's mask (all of an actor's "
        "envs ask together, so they share a batch); 'bounded': act on the newest mask, but wait when it is "
        "older than actors.max_mask_age steps; 'gt_local': ground truth in the actor, no service.",
    )
    max_mask_age: int = setting(
        4, "mask_sync='bounded': the oldest mask (in env steps since the frame the detector saw) an env may "
        "act on; past it the env waits for its request in flight (0 behaves like 'block').", ge=0,
    )
    mask_tracking: Literal["off", "lk", "pose", "fused"] = setting(
        "off", "Between detector replies carry the last detected box forward onto each new camera frame: "
        "'lk' (pyramidal Lucas-Kanade optical flow on points inside the box, OpenCV) or 'pose' (the box's "
        "corners lifted onto the table plane from the camera pose its frame was taken at, the arm's forward "
        "kinematics, and projected from the current pose: actors/masks/pose.py); each reply re-anchors "
        "it. A lost track gives an empty mask (counted: mask_track_lost). 'fused' lifts every reply the same "
        "way but keeps one estimate per episode of where the goal lies: a box elsewhere (a distractor under "
        "the prompt) is held as a candidate until a second reply confirms it, a miss keeps the estimate "
        "(actors/masks/fusion.py). mask_age stays the detector's age.",
    )
    first_frame: Literal["wait", "empty"] = setting(
        "wait", "At an episode's first step wait for its mask, or act on an empty one. While an env "
        "waits, the actor's other envs go on acting; the actor itself waits only when all of them do."
    )
    mask_timeout_s: float = setting(2.0, "Seconds to wait for a detector reply before going on with the last mask.", gt=0)
    max_chunks_in_flight: int = setting(
        4, "Chunks an actor may send beyond what the learner acknowledged before it pauses.", ge=1
    )
    weights_poll: bool = setting(True, "Swap in newly published policy weights between steps (never waits).")
    weights_check_s: float = setting(
        5.0, "Seconds between an actor's asks for weights newer than its own (it also asks a second after "
        "an ack names a version it lacks): recovers a version its link dropped or missed. 0: never ask.", ge=0,
    )
    deterministic: bool = setting(False, "Act with the policy mean instead of sampling.")
    restart_limit: int = setting(3, "Times the launcher restarts a crashed (or hung) process before giving up on it.", ge=0, le=999)
    on_detector_loss: Literal["continue", "pause"] = setting(
        "continue", "When no detector service is alive: go on with the last mask (counted) or pause until one is back."
    )
    inference: Literal["local", "service"] = setting(
        "local", "Where an actor's policy forward runs. 'local': in the actor (actors.device). 'service': each step "
        "the actor sends its envs' observations, in one message, to an inference service (SEED RL's design), "
        "which batches the requests of every actor into one forward of the current policy and answers actions, "
        "log-probs, values and the policy version it ran (recorded on each transition). Worth it where one "
        "forward serves many actors: a GPU box (the service takes the GPU: inference.device; each local actor "
        "would hold a CUDA context of its own), many actors, a big network (224 px). On a few CPU cores the "
        "extra process and round trip can cost more than the batching saves "
        "(results/benchmarks/inference_service.json). gcrl launch starts inference.replicas services.",
    )
    inference_timeout_s: float = setting(
        2.0, "actors.inference='service': seconds an actor waits for an answer before it says so (log and status) "
        "and asks again; it goes on asking until the service answers.", gt=0,
    )
    on_mask_error: Literal["last", "empty"] = setting(
        "last", "When a mask request brings no mask (refused by the service, timed out, no detector, a reply that "
        "does not decode; counted as mask_error/<kind>, archived): act on the last mask, or on an empty one.",
    )


@dataclass(frozen=True)
class DetectorConfig(Section):
    """The batched detector service."""

    backend: str = setting(
        "oracle", "Which detector answers mask requests ('refusing': fault injection, see refuse_kind).",
        choices=DETECTOR_BACKENDS, fix="a new backend: one row in protocol.config.DETECTOR_BACKENDS",
    )
    replicas: int = setting(
        1, "Detector services gcrl launch starts for the run, each its own process (one per GPU, say; a "
        "multi-host run starts them by hand, each with its own --name): actors spread their requests over the "
        "live ones, and drop one that dies within zenoh.lease_s.", ge=1
    )
    max_batch: int = setting(16, "Most requests run in one backend call.", ge=1)
    max_wait_ms: float = setting(
        20.0, "Longest wait for a batch to fill, counted from its first queued request (with gather, a batch "
        "goes sooner, once every client env expected is in: benchmarks/parts/detector_batching.py).", ge=0
    )
    gather: bool = setting(
        True, "Release a batch as soon as every client env expected (one seen in either of the last two "
        "batches) has a request queued, not only at max_wait_ms: a long max_wait_ms then gathers every actor's "
        "next requests into one backend call, and costs nothing once all are in."
    )
    queue_size: int = setting(256, "Requests held waiting; beyond this new ones are refused with 'overloaded'.", ge=1)
    deadline_ms: float = setting(5000.0, "Requests queued longer than this are answered with an error, not run.", gt=0)
    frame_encoding: Literal["raw", "png", "jpeg"] = setting(
        "raw",
        "How actors encode detector frames: 'raw' is cheapest on one host (3 ms vs 15 ms jpeg for 800x800); "
        "'jpeg' is ~90x smaller, for a detector across a network (figures in protocol/README.md).",
    )
    model_dir: str = setting(
        "", "Local directory of the transformers model (grounding_dino / owlvit), as written by save_pretrained; "
        "never downloaded. Empty: the environment variable GCRL_DETECTOR_MODEL_DIR."
    )
    box_threshold: float = setting(0.55, "Minimum box score (above 1: no box passes).", ge=0)
    text_threshold: float = setting(0.25, "Minimum text-token score (GroundingDINO).", ge=0, le=1)
    box_select: Literal["top", "all"] = setting("top", "Draw the top-scoring box or every box above threshold.")
    max_box_area_frac: float = setting(
        0.8, "Reject boxes covering more than this fraction of the frame (often the gripper's own fingers). "
        "From the paper's follow-up work, not the paper: 1.0 turns it off (paper.toml); 0 rejects every box.", ge=0, le=1
    )
    device: str = device_setting("auto", "'auto' (CUDA when present), 'cpu', 'cuda' or 'cuda:N'.")
    half_precision: bool = setting(True, "Use float16 on CUDA.")
    miss_prob: float = setting(0.05, "Chance a visible goal is not detected.", ge=0, le=1)
    confusion_prob_per_distractor: float = setting(
        0.05, "Chance, per visible distractor, that a distractor's box is returned instead.", ge=0, le=1
    )
    edge_miss_prob: float = setting(
        0.0, "Chance a goal whose box touches the frame's edge (a partial view) is not detected; "
        "replaces miss_prob where larger. G.DINO finds cut-off objects less often.", ge=0, le=1
    )
    similar_confusion_prob: float = setting(
        0.0, "Extra confusion chance per visible distractor of a size similar to the goal's "
        "(box areas within a factor 2), added to confusion_prob_per_distractor's.", ge=0, le=1
    )
    finger_box_prob: float = setting(
        0.0, "Chance the box lands on the gripper's own fingers (the lower 90% of the frame, "
        "as in a wrist camera that sees them); max_box_area_frac drops it when below 0.9.", ge=0, le=1
    )
    jitter_frac: float = setting(0.05, "Box corner noise, as a fraction of the box size (std).", ge=0)
    latency_ms: float = setting(0.0, "Added latency per backend call (ms).", ge=0)
    latency_per_image_ms: float = setting(0.0, "Added latency per image in a call (ms).", ge=0)
    seed: int = setting(0, "Seed of the backend's randomness (the noisy oracle's errors, which batches are refused).", ge=0)
    refuse_kind: str = setting(
        "backend", "How a refused batch is answered: with that service error kind, or 'never_answer' "
        "(the batch is held until the service stops; actors see timeouts).", choices=SERVICE_REFUSALS + ("never_answer",),
    )
    refuse_prob: float = setting(
        1.0, "Chance that a batch is refused (seeded by detector.seed); the others get the oracle's boxes.", ge=0, le=1,
    )
    stats_interval_s: float = setting(2.0, "Seconds between published stats.", gt=0)


@dataclass(frozen=True)
class InferenceConfig(Section):
    """The policy inference service (``gcrl inference``), used when ``actors.inference = "service"``."""

    replicas: int = setting(
        1, "Inference services gcrl launch starts when actors.inference = 'service' (each actor asks one of "
        "the live ones, by its id); a multi-host run may start more by hand, each with its own --name.", ge=0,
    )
    device: str = device_setting("auto", "'auto' (CUDA when present), 'cpu', 'cuda' or 'cuda:N'.")
    cpu_threads: int = setting(1, "Torch threads of the forward on a CPU.", ge=1)
    max_batch: int = setting(
        256, "Most observations in one forward (a request is never split: one larger than this runs alone).", ge=1
    )
    max_wait_ms: float = setting(
        2.0, "Longest wait for more requests after the first of a batch arrived; a batch goes sooner once every "
        "actor seen in either of the last two batches has a request in.", ge=0,
    )
    weights_check_s: float = setting(
        5.0, "Seconds between asks for weights newer than its own (recovers a version its subscription "
        "missed), as actors.weights_check_s. 0: never ask.", ge=0,
    )
    stats_interval_s: float = setting(2.0, "Seconds between published stats.", gt=0)


@dataclass(frozen=True)
class LearnerConfig(Section):
    """The PPO learner."""

    device: str = device_setting("auto", "'auto' (CUDA when present), 'cpu', 'cuda' or 'cuda:N'.")
    steps_per_update: int = setting(2048, "Environment steps gathered per PPO update (all actors together).", ge=1)
    minibatch_size: int = setting(64, "Samples per gradient step.", ge=1)
    epochs: int = setting(10, "Passes over each batch (0: no gradient step, as benchmarks measure the rest).", ge=0)
    learning_rate: float = setting(3e-4, "Initial learning rate.", gt=0)
    lr_schedule: Literal["linear", "constant"] = setting("linear", "Learning-rate schedule over total_steps.")
    clip_range: float = setting(0.1, "Initial PPO clip range.", gt=0)
    clip_schedule: Literal["linear", "constant"] = setting("linear", "Clip-range schedule over total_steps.")
    gamma: float = setting(0.99, "Discount factor.", ge=0, le=1)
    gae_lambda: float = setting(0.95, "GAE lambda.", ge=0, le=1)
    reward_scale: float = setting(
        1.0, "Rewards are multiplied by this before GAE. Returns of -20 and more (the paper's reward over "
        "long episodes) make the value loss swamp the policy's gradient under grad-norm clipping and "
        "saturate the value head; 0.1 keeps them near 1.", gt=0,
    )
    entropy_coef: float = setting(0.01, "Entropy bonus.", ge=0)
    value_coef: float = setting(0.5, "Value-loss weight.", ge=0)
    max_grad_norm: float = setting(0.5, "Gradient-norm clip.", gt=0)
    ratio_clamp: float = setting(20.0, "Hard clamp of the importance ratio to [1/x, x] for stale samples.", ge=1)
    max_policy_lag: int = setting(8, "Samples from policies more than this many versions old are dropped.", ge=0)
    hidden: int = setting(512, "Units in each of the two layers of the policy and value heads (paper: 512; 1024 goal image).", ge=1)
    vector_features: int = setting(16, "Units of the linear layer over proprioception and one-hot goal.", ge=1)
    cnn_channels: int = setting(
        32, "Channels of the CNN's first layer; its second and third have twice as many (the paper's: 32, so "
        "32, 64, 64). The learner's update is mostly these convolutions: 16 halves its CPU per sample "
        "at 48 px (results/README.md, section 14).", ge=1,
    )
    log_std_init: float = setting(0.0, "Initial log standard deviation of the Gaussian policy.")
    activation: Literal["tanh", "relu"] = setting(
        "tanh", "Activation of the policy and value heads' hidden layers: the paper's heads use 'relu'; "
        "'tanh' is SB3's PPO default and what the CPU configs learned with."
    )
    init: Literal["torch", "sb3"] = setting(
        "torch", "Initial weights: 'torch' (PyTorch's defaults, the action output orthogonal with gain 0.01) or "
        "'sb3' (stable-baselines3's ortho_init, what the paper's code trained with)."
    )
    precision: Literal["float32", "bfloat16"] = setting(
        "float32", "Arithmetic of the update's forward and backward passes. 'bfloat16' runs them under "
        "torch.autocast (convolutions and matrix products in bfloat16; weights, optimizer, losses and acting "
        "stay float32): about 1.4x faster on CPUs with AMX or AVX512-BF16 and on CUDA (benchmarks/parts/ppo_update.py), "
        "about 8x slower on CPUs without them (results/benchmarks/ppo_update_avx2.json: keep float32 there). "
        "Not yet shown to learn as well as float32 here."
    )
    normalize_advantages: bool = setting(True, "Standardise advantages per minibatch.")
    random_shift_px: int = setting(
        0, "Image augmentation in the update: each minibatch sample's camera and mask shifted together by up "
        "to this many pixels (DrQ's random shift; 0: off). About 4 px at 84 px in DrQ.", ge=0,
    )
    checkpoint_interval_s: float = setting(300.0, "Seconds between checkpoints (one is always written at exit).", gt=0)
    weights_congestion: Literal["block", "drop"] = setting(
        "block", "Zenoh congestion control of published weights. 'block': every version reaches every live "
        "actor, but a host that drops off can hold the router (and so every host) until Zenoh gives its link "
        "up, up to zenoh.lease_s. 'drop': no such stall, but large weights on slow links may be dropped "
        "(actors then fetch them about a second later by asking; see actors.weights_check_s).",
    )
    stats_interval_s: float = setting(2.0, "Seconds between published stats.", gt=0)
    malloc_keep_mib: int = setting(
        512, "The learner's process keeps freed memory up to this size for reuse (glibc's malloc: allocations "
        "up to it come from the heap, and up to it of free heap is kept). Without it every minibatch's large "
        "tensors are mapped afresh from the kernel and page-faulted in: kept, a CPU update at 48 px ran 1.23x "
        "faster (results/benchmarks/learner_malloc.json). It holds the update's working set (about 110 MB more "
        "resident at 48 px). 0: glibc's defaults; other C libraries: no effect.", ge=0,
    )
    onednn_linear: Literal["auto", "on", "off"] = setting(
        "auto", "Run the policy's large linear products on the CPU by oneDNN instead of MKL (learner and actors): "
        "the same float32 arithmetic summed in another order. 'auto': where PyTorch reports the CPU as AVX-512, "
        "where it made the update 1.15x faster (an AMD EPYC; on an AVX2-only one it was 0.94x, so there it is "
        "off; results/benchmarks/linear_kernels*.json). 'on' / 'off': on every CPU (protocol/linear_kernels.py)."
    )
    torch_threads: int = setting(
        0, "CPU threads for torch in the learner (0: torch's default, all cores); fewer leaves cores to actors.", ge=0
    )
    waiting_log_s: float = setting(10.0, "Log 'waiting for actors' (and say so in stats) after this long without a chunk.", gt=0)


@dataclass(frozen=True)
class ArchiveConfig(Section):
    """The MCAP rollout archive."""

    enabled: bool = setting(True, "Archive rollouts to runs/<id>/rollouts/*.mcap.")
    every_k_episodes: int = setting(1, "Archive every k-th episode of each env (1: all).", ge=1)
    only_eval: bool = setting(False, "Archive only evaluation runs.")
    image_encoding: Literal["png", "jpeg", "raw"] = setting(
        "raw",
        "How camera frames are stored: 'raw' (foxglove.RawImage; with lz4 chunks as small as png and ~30x "
        "cheaper to write, see docs/archive.md), 'png' or 'jpeg' (foxglove.CompressedImage; masks stay png).",
    )
    rotate_episodes: int = setting(50, "Start a new file after this many episodes.", ge=1)
    rotate_mib: float = setting(256.0, "Start a new file (at the next episode boundary) past this size.", gt=0)
    compression: Literal["zstd", "lz4", "none"] = setting("lz4", "MCAP chunk compression.")
    chunk_kib: int = setting(
        256, "MCAP chunk size; a crash loses at most the unfinished chunk (at 224 px, 1024 costs the same "
        "CPU a step: docs/archive.md).", ge=1
    )
    chunk_crc: bool = setting(
        True, "Write each chunk's CRC-32, which readers and `gcrl recover` check to tell damage from data. "
        "False saves a fifth to a quarter of the writing CPU at 224 px; a SIGKILL's cut is found without it."
    )


@dataclass(frozen=True)
class LoggingConfig(Section):
    """Experiment tracking: the learner's TensorBoard files and, as an option, Weights & Biases."""

    tensorboard: bool = setting(
        True, "Write TensorBoard event files to runs/<id>/tensorboard: every metric, the resolved config as "
        "text, the hyperparameters (HPARAMS tab) and episode videos."
    )
    video_every_updates: int = setting(
        10, "Every this many PPO updates the learner takes the newest finished episode from the run's archive "
        "(on its host) and logs it as a video (wrist camera | goal mask); 0: never.", ge=0
    )
    video_max_frames: int = setting(100, "Frames of such a video at most (an episode's steps, evenly thinned).", ge=2)
    wandb: bool = setting(
        False, "Also log to Weights & Biases: metrics, config, videos (the optional extra: pip install -e '.[wandb]')."
    )
    wandb_project: str = setting("gcrl", "W&B project.")
    wandb_entity: str = setting("", "W&B entity (user or team); empty: the account's default.")
    wandb_mode: Literal["", "online", "offline", "disabled"] = setting(
        "", "W&B mode: 'online', 'offline' (no account needed; `wandb sync` uploads later) or '' (WANDB_MODE, "
        "else wandb's default)."
    )


@dataclass(frozen=True)
class SystemConfig(Section):
    """A whole run: every process loads this from the same TOML file."""

    run: RunConfig = field(default_factory=RunConfig)
    env: EnvConfig = field(default_factory=EnvConfig)
    actors: ActorsConfig = field(default_factory=ActorsConfig)
    detector: DetectorConfig = field(default_factory=DetectorConfig)
    learner: LearnerConfig = field(default_factory=LearnerConfig)
    inference: InferenceConfig = field(default_factory=InferenceConfig)
    archive: ArchiveConfig = field(default_factory=ArchiveConfig)
    zenoh: ZenohConfig = field(default_factory=ZenohConfig)
    logging: LoggingConfig = field(default_factory=LoggingConfig)

    def __post_init__(self) -> None:
        super().__post_init__()  # each section checked what its fields declare; what follows spans keys
        if self.learner.minibatch_size > self.learner.steps_per_update:
            raise ConfigError(
                f"learner.minibatch_size = {self.learner.minibatch_size} is larger than "
                f"learner.steps_per_update = {self.learner.steps_per_update}"
            )
        if self.actors.mask_tracking != "off" and self.actors.mask_sync == "gt_local":
            raise ConfigError(
                f"actors.mask_tracking = {self.actors.mask_tracking!r} tracks detector boxes, but "
                "actors.mask_sync = 'gt_local' computes ground truth every step; set mask_tracking = 'off' "
                "or take masks from the detector service (mask_sync = 'latest' or 'bounded')"
            )
        late_gt = self.env.gt_mask_delay_steps or self.env.gt_box_jitter_frac
        if late_gt and self.env.goal_mode == "mask" and self.actors.mask_sync != "gt_local":
            raise ConfigError(
                "env.gt_mask_delay_steps / env.gt_box_jitter_frac shape ground-truth masks, but actors.mask_sync = "
                f"{self.actors.mask_sync!r} takes masks from the detector service; set actors.mask_sync = "
                "'gt_local', or give the detector its latency and jitter (detector.latency_ms, detector.jitter_frac)"
            )
        if self.actors.inference == "service" and self.inference.replicas == 0:
            raise ConfigError(
                "actors.inference = 'service' but inference.replicas = 0: no inference service would answer the "
                "actors; set inference.replicas to 1 or more, or actors.inference = 'local'"
            )
        if self.env.mask_source != self.derived_mask_source:  # a derived value, set as the config is built
            # A new section, not an edit of the caller's (an EnvConfig may serve elsewhere too).
            object.__setattr__(self, "env", dataclasses.replace(self.env, mask_source=self.derived_mask_source))

    @property
    def derived_mask_source(self) -> MaskSource:
        """``env.mask_source`` in a run: the actors decide where masks come from (the env's own
        ground truth with mask_sync 'gt_local', else the detector service); other goal modes
        keep the env's setting (it draws no mask)."""
        if self.env.goal_mode != "mask":
            return self.env.mask_source
        return "gt" if self.actors.mask_sync == "gt_local" else "external"

    @property
    def run_dir(self) -> str:
        return self.run.dir or f"runs/{self.run.id}"

    @property
    def detector_frame_size(self) -> int:
        """Side of the frames actors send: oracles read boxes, not pixels, so they get the small frame."""
        if DETECTOR_BACKENDS[self.detector.backend].needs_frame:
            return self.env.detector_size
        return self.env.image_size

    @property
    def goal_condition(self) -> str:
        """'onehot', 'image', 'gt_mask' or 'detector_mask': see :func:`goal_condition`."""
        return goal_condition(self.env.goal_mode, self.actors.mask_sync, self.detector.backend)

    @property
    def uses_inference_service(self) -> bool:
        return self.actors.inference == "service"

    @property
    def uses_detector_service(self) -> bool:
        return self.env.goal_mode == "mask" and self.actors.mask_sync != "gt_local"


for _spec in DETECTOR_BACKENDS.values():
    check_backend_spec(_spec)  # the built-in rows, as declare_backend checks a plugin's
