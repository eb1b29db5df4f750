"""The wire codec: every message round-trips, and nothing but ProtocolError comes out of a
decoder, whatever bytes it is handed."""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from protocol import codec, keys
from protocol.codec import ProtocolError, decode
from protocol.messages import (
    ActReply,
    ActRequest,
    ChunkAck,
    Control,
    EpisodeReport,
    EpisodeSummary,
    MaskReply,
    MaskRequest,
    PolicyWeights,
    Stats,
    StepRecord,
    TrajectoryChunk,
)

RNG = np.random.default_rng(0)


def _frame(h: int = 16, w: int = 16) -> np.ndarray:
    frame = np.zeros((h, w, 3), np.uint8)
    frame[..., 0] = np.linspace(0, 255, w, dtype=np.uint8)  # a red gradient, as a render would give
    frame[4:10, 3:9] = (20, 200, 40)
    return frame


def samples() -> list:
    episode = EpisodeSummary(
        actor_id=1, env_id=0, episode=3, seed=7, goal="apple", prompt="apple", objects=["apple", "cup"],
        n_objects=2, episode_return=12.5, length=40, success=True, touched=True, terminated=True,
        policy_version_first=2, policy_version_last=3, mask_timeouts=1,
    )
    steps = 5
    return [
        MaskRequest(
            run_id="run-a", actor_id=2, env_id=1, request_id=99, prompt="rubber duck", frame=_frame(),
            policy_size=224, sent_unix_s=1.5, step=4, n_objects=2,
            gt_boxes=np.array([[1, 2, 8, 9], [0, 0, 4, 4]], np.float32), gt_labels=["rubber duck", "cup"],
            gt_segmentation=np.arange(256, dtype=np.uint8).reshape(16, 16),
        ),
        MaskReply(
            request_id=99, ok=True, env_id=1, actor_id=2, frame_size=[16, 16],
            boxes=np.array([[1, 2, 8, 9]], np.float32), scores=np.array([0.9], np.float32),
            labels=["rubber duck"], chosen=[0], backend="oracle", queue_ms=1.0, inference_ms=2.0, batch_size=3,
        ),
        MaskReply(request_id=5, ok=False, error_kind="deadline", error="waited too long"),
        TrajectoryChunk(
            run_id="run-a", actor_id=1, env_id=0, chunk_index=4,
            actions=RNG.normal(size=(steps, 7)).astype(np.float32),
            log_probs=np.zeros(steps, np.float32), values=np.ones(steps, np.float32),
            rewards=np.arange(steps, dtype=np.float32), terminated=np.array([0, 0, 0, 0, 1], bool),
            truncated=np.zeros(steps, bool), policy_versions=np.full(steps, 3, np.int64),
            mask_age=np.zeros(steps, np.int32), truncation_values=np.zeros(steps, np.float32),
            obs={"rgb": RNG.integers(0, 255, (steps, 3, 8, 8), dtype=np.uint8),
                 "proprio": np.zeros((steps, 15), np.float32)},
            next_value=0.25, episodes=[episode], collect_s=0.5,
        ),
        PolicyWeights(run_id="run-a", version=3, state=bytes(range(256)) * 4, architecture={"hidden": 512},
                      learner_id="l1"),
        ChunkAck(actor_id=1, chunks_received=10, policy_version=3, learner_id="l1"),
        Stats(role="detector", name="detector", pid=123, unix_time=2.0, status="serving",
              figures={"requests_per_s": 10.0}, notes=["ok"]),
        StepRecord(actor_id=1, env_id=0, episode=2, step=3, action=[0.1] * 7, reward=0.5, terminated=False,
                   truncated=False, proprio=[0.0] * 15, policy_version=3, log_prob=-1.0, value=0.2,
                   mask_age=1, success=True, distance=0.1),
        Control(command="stop", reason="budget"),
        EpisodeReport(run_id="run-a", summary=episode),
        ActRequest(run_id="run-a", actor_id=1, request_id=7, deterministic=True,
                   obs={"rgb": RNG.integers(0, 255, (2, 3, 8, 8), dtype=np.uint8),
                        "proprio": np.zeros((2, 15), np.float32)}),
        ActReply(request_id=7, ok=True, actor_id=1, policy_version=3, actions=np.zeros((2, 7), np.float32),
                 log_probs=np.zeros(2, np.float32), values=np.ones(2, np.float32), queue_ms=0.5, forward_ms=2.0,
                 batch_observations=6),
        ActReply(request_id=-1, ok=False, error_kind="bad_request", error="malformed"),
    ]


def assert_same(a, b) -> None:
    assert type(a) is type(b)
    for name, value in vars(a).items():
        other = getattr(b, name)
        if isinstance(value, np.ndarray):
            assert value.dtype == other.dtype and value.shape == other.shape, name
            np.testing.assert_array_equal(value, other, err_msg=name)
        elif isinstance(value, dict) and value and isinstance(next(iter(value.values())), np.ndarray):
            assert value.keys() == other.keys()
            for key in value:
                np.testing.assert_array_equal(value[key], other[key], err_msg=f"{name}/{key}")
        else:
            assert value == other, name


def test_samples_cover_every_registered_message():
    assert {type(m) for m in samples()} == set(codec._REGISTRY.values())


@pytest.mark.parametrize("encoding", ["raw", "png"])
@pytest.mark.parametrize("message", samples(), ids=lambda m: type(m).__name__)
def test_round_trip_is_exact(message, encoding):
    payload = message.encode(encoding)
    assert_same(message, type(message).decode(payload))
    assert_same(message, decode(payload))


def test_jpeg_frames_are_close_and_label_maps_stay_exact():
    request = samples()[0]
    back = MaskRequest.decode(request.encode("jpeg"))
    assert np.abs(back.frame.astype(int) - request.frame.astype(int)).mean() < 12  # a channel swap gives ~90
    # gt_segmentation is a label map: JPEG would corrupt it, so it travels losslessly.
    np.testing.assert_array_equal(back.gt_segmentation, request.gt_segmentation)


def test_compressed_frames_are_true_rgb_files():
    import cv2

    payload = samples()[0].encode("png")
    png = payload[payload.index(b"\x89PNG"):]
    bgr = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    # cv2 reads BGR; the frame's red gradient must land in cv2's channel 2
    np.testing.assert_array_equal(bgr[0, :, 2], _frame()[0, :, 0])


def test_decoding_as_the_wrong_class_names_both():
    with pytest.raises(ProtocolError, match="expected a MaskReply message, got a Control"):
        MaskReply.decode(Control(command="stop").encode())


def test_float64_boxes_are_sent_as_the_field_dtype():
    request = samples()[0]
    request.gt_boxes = request.gt_boxes.astype(np.float64)
    assert MaskRequest.decode(request.encode()).gt_boxes.dtype == np.float32


# ---- malformed input: only ProtocolError, each with a message -----------------------------

ENCODED = [(m, enc, m.encode(enc)) for m in samples() for enc in ("raw", "png", "jpeg")]


def only_protocol_error(payload, cls=None) -> None:
    """Decoding either succeeds or raises ProtocolError with a message; nothing else."""
    for decoder in (decode, cls.decode if cls else decode):
        try:
            message = decoder(payload)
        except ProtocolError as exc:
            assert str(exc)
        else:
            message.encode()  # a message that decodes must be usable


def split(payload: bytes) -> tuple[tuple, dict, bytes]:
    prefix = codec._PREFIX.unpack_from(payload, 0)
    start = codec._PREFIX.size
    header = json.loads(payload[start : start + prefix[4]])
    return prefix, header, payload[start + prefix[4]:]


def join(prefix: tuple, header: dict | bytes, body: bytes) -> bytes:
    raw = header if isinstance(header, bytes) else json.dumps(header).encode()
    return codec._PREFIX.pack(prefix[0], prefix[1], prefix[2], prefix[3], len(raw)) + raw + body


json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=20),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4),
    max_leaves=12,
)
fuzz = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
sample_index = st.integers(0, len(ENCODED) - 1)


@fuzz
@given(st.binary(max_size=2048))
def test_random_bytes(data):
    only_protocol_error(data)
    only_protocol_error(b"GCRL\x01" + data)


@fuzz
@given(sample_index, st.data())
def test_bit_flips(index, data):
    message, _, payload = ENCODED[index]
    buf = bytearray(payload)
    for _ in range(data.draw(st.integers(1, 8))):
        bit = data.draw(st.integers(0, len(buf) * 8 - 1))
        buf[bit // 8] ^= 1 << (bit % 8)
    only_protocol_error(bytes(buf), type(message))


@fuzz
@given(sample_index, st.data())
def test_truncations_and_trailing_bytes(index, data):
    message, _, payload = ENCODED[index]
    cut = data.draw(st.integers(0, len(payload) - 1))
    with pytest.raises(ProtocolError):
        type(message).decode(payload[:cut])
    with pytest.raises(ProtocolError):
        type(message).decode(payload + data.draw(st.binary(min_size=1, max_size=16)))


@fuzz
@given(sample_index, st.data())
def test_header_edits(index, data):
    message, _, payload = ENCODED[index]
    prefix, header, body = split(payload)
    table = data.draw(st.sampled_from(["f", "a"]))
    names = sorted(header[table]) or ["x"]
    name = data.draw(st.sampled_from(names + ["not_a_field"]))
    header[table][name] = data.draw(json_values)
    only_protocol_error(join(prefix, header, body), type(message))


@fuzz
@given(sample_index, st.data())
def test_array_descriptor_edits(index, data):
    message, _, payload = ENCODED[index]
    prefix, header, body = split(payload)
    if not header["a"]:
        return
    name = data.draw(st.sampled_from(sorted(header["a"])))
    desc = header["a"][name]
    slot = data.draw(st.integers(0, 4))
    desc[slot] = data.draw(
        [st.sampled_from(codec.ALLOWED_DTYPES + ("object", "<U4")),
         st.lists(st.integers(-2, 2**33), max_size=7),
         st.sampled_from(["raw", "png", "jpeg", "zip"]),
         st.integers(-5, len(body) + 5), st.integers(-5, len(body) + 5)][slot] | json_values
    )
    only_protocol_error(join(prefix, header, body), type(message))


@fuzz
@given(st.binary(max_size=64), st.integers(0, 2**16 - 1), st.integers(0, 2**16 - 1), st.integers(0, 255))
def test_garbage_headers_and_bad_kind_version(header, kind, version, wire):
    only_protocol_error(codec._PREFIX.pack(b"GCRL", wire, kind, version, len(header)) + header)


@pytest.mark.parametrize("message", samples(), ids=lambda m: type(m).__name__)
def test_wrong_version_kind_and_wire_each_say_so(message):
    prefix, header, body = split(message.encode())
    with pytest.raises(ProtocolError, match="schema version 999"):
        decode(join((prefix[0], prefix[1], prefix[2], 999, 0), header, body))
    with pytest.raises(ProtocolError, match="unknown message kind 4242"):
        decode(join((prefix[0], prefix[1], 4242, prefix[3], 0), header, body))
    with pytest.raises(ProtocolError, match="wire version 9"):
        decode(join((prefix[0], 9, prefix[2], prefix[3], 0), header, body))
    with pytest.raises(ProtocolError, match="not a gcrl message"):
        decode(join((b"JUNK", prefix[1], prefix[2], prefix[3], 0), header, body))


def test_shape_that_does_not_match_its_bytes():
    prefix, header, body = split(samples()[0].encode("raw"))
    header["a"]["frame"][1] = [16, 17, 3]
    with pytest.raises(ProtocolError, match="needs 816 bytes, payload has 768"):
        decode(join(prefix, header, body))
    prefix, header, body = split(samples()[0].encode("png"))
    header["a"]["frame"][1] = [16, 17, 3]
    with pytest.raises(ProtocolError, match="header says"):
        decode(join(prefix, header, body))


def test_a_small_png_claiming_a_huge_image_is_refused_before_decoding():
    prefix, header, body = split(samples()[0].encode("png"))
    offset, nbytes = header["a"]["frame"][3:5]
    png = bytearray(body[offset : offset + nbytes])
    png[16:24] = struct.pack(">II", 60000, 60000)  # IHDR width, height
    header["a"]["frame"][1] = [60000, 60000, 3]
    body = body[:offset] + bytes(png) + body[offset + nbytes:]
    with pytest.raises(ProtocolError):
        decode(join(prefix, header, body))


@pytest.mark.parametrize("prompt", [5, None, ["apple"], {"t": 1}, "\ud800", "", "x" * 600])
def test_prompt_must_be_text(prompt):
    prefix, header, body = split(samples()[0].encode())
    header["f"]["prompt"] = prompt
    raw = json.dumps(header).encode()  # json escapes the lone surrogate as \ud800
    with pytest.raises(ProtocolError, match="prompt"):
        MaskRequest.decode(join(prefix, raw, body))


def test_oversized_payload_is_refused(monkeypatch):
    payload = samples()[0].encode("raw")
    monkeypatch.setattr(codec, "MAX_MESSAGE_BYTES", len(payload) - 1)
    with pytest.raises(ProtocolError, match="exceeds"):
        decode(payload)


def test_huge_integers_and_floats_are_protocol_errors():
    prefix, header, body = split(samples()[0].encode())
    raw = json.dumps(header).encode().replace(b'"sent_unix_s": 1.5', b'"sent_unix_s": ' + b"9" * 5000)
    with pytest.raises(ProtocolError):
        decode(join(prefix, raw, body))
    raw = json.dumps(header).encode().replace(b'"sent_unix_s": 1.5', b'"sent_unix_s": ' + b"9" * 400)
    with pytest.raises(ProtocolError, match="too large"):
        decode(join(prefix, raw, body))


def test_an_array_in_place_of_a_scalar_field():
    prefix, header, body = split(samples()[0].encode())
    desc = header["a"].pop("gt_segmentation")
    header["a"]["prompt"] = desc
    with pytest.raises(ProtocolError, match="not an array field"):
        decode(join(prefix, header, body))


def test_overlapping_arrays_are_refused():
    prefix, header, body = split(samples()[4].encode())  # PolicyWeights: one bytes array
    header["a"]["state"][4] //= 2
    header["a"]["extra"] = list(header["a"]["state"])  # same bytes twice
    with pytest.raises(ProtocolError):
        decode(join(prefix, header, body))


def test_keys_start_with_the_run_id():
    run = "exp-7"
    built = [
        keys.mask_requests(run), keys.trajectories(run), keys.trajectories(run, 3), keys.chunk_acks(run, 2),
        keys.weights(run), keys.latest_weights(run), keys.stats(run), keys.stats(run, "detector", "d0"),
        keys.liveliness(run), keys.liveliness(run, "actor", "a1"), keys.control(run),
    ]
    import inspect

    # and every key builder there is, including ones added later
    for name, builder in inspect.getmembers(keys, inspect.isfunction):
        if builder.__module__ == keys.__name__ and not name.startswith(("_", "parse")):
            needed = [p for p in inspect.signature(builder).parameters.values() if p.default is p.empty][1:]
            built.append(builder(run, *[0 if p.annotation in (int, "int") else "x" for p in needed]))
    assert len(built) > 11 and all(k.split("/")[0] == run for k in built)
    assert keys.parse_liveliness(keys.liveliness(run, "detector", "d0")) == ("detector", "d0")
    from protocol.config_loading import ConfigError

    for bad in ("", "a/b", "a*", "x y", "$r"):
        with pytest.raises(ConfigError):
            keys.mask_requests(bad)


# --- batches: several messages in one payload (an actor's mask requests for all its envs) ---
def test_a_batch_keeps_its_messages_in_order():
    requests = [MaskRequest(run_id="r", actor_id=1, env_id=i, request_id=10 + i, prompt="apple",
                            frame=np.full((4, 5, 3), i, np.uint8)) for i in range(3)]
    payload = codec.frame_batch([r.encode() for r in requests])
    assert codec.is_batch(payload) and not codec.is_batch(requests[0].encode())
    decoded = [MaskRequest.decode(part) for part in codec.split_batch(payload)]
    assert [(r.env_id, r.request_id, int(r.frame[0, 0, 0])) for r in decoded] == [(0, 10, 0), (1, 11, 1), (2, 12, 2)]
    with pytest.raises(ValueError, match="1 to"):
        codec.frame_batch([])


@fuzz
@given(st.binary(max_size=512), st.data())
def test_a_malformed_batch_is_a_protocol_error(data, draw):
    payload = bytearray(codec.frame_batch([ENCODED[0][2], ENCODED[1][2]]))
    for _ in range(draw.draw(st.integers(1, 6))):
        bit = draw.draw(st.integers(0, len(payload) * 8 - 1))
        payload[bit // 8] ^= 1 << (bit % 8)
    for candidate in (bytes(payload), b"GCRB" + data, bytes(payload[:draw.draw(st.integers(0, len(payload) - 1))])):
        try:
            for part in codec.split_batch(candidate):
                decode(part)
        except ProtocolError:
            pass
