"""The transformers backends' real loading and batched inference code, on tiny randomly
initialised GroundingDINO and OWL-ViT models that the tests build and save offline."""

from __future__ import annotations

import dataclasses
import json
import os
import uuid
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("USE_HUB_KERNELS", "0")

torch = pytest.importorskip("torch")
torch.set_num_threads(1)  # the tiny models gain nothing from threads on a shared CPU
transformers = pytest.importorskip("transformers")

from detector_service.backends import build_backend, select_boxes  # noqa: E402
from protocol.config import DetectorConfig, RunConfig, SystemConfig  # noqa: E402
from protocol.config_loading import ConfigError  # noqa: E402
from protocol.messages import MaskReply, MaskRequest  # noqa: E402
from testkit.loopback import private_config  # noqa: E402

PROMPTS = ["apple", "rubber duck", "alarm clock"]


def requests(same_size: bool = False) -> list[MaskRequest]:
    """Three frames with different prompts; the second is 120x160 unless ``same_size``."""
    rng = np.random.default_rng(0)
    shapes = [(200, 200, 3), (200, 200, 3) if same_size else (120, 160, 3), (200, 200, 3)]
    return [MaskRequest(run_id="r", actor_id=0, env_id=i, request_id=i, prompt=p,
                        frame=rng.integers(0, 255, shape, dtype=np.uint8))
            for i, (p, shape) in enumerate(zip(PROMPTS, shapes))]


def _byte_alphabet() -> list[str]:
    """The byte-to-printable-character table byte-level BPE vocabularies (CLIP's) are built on."""
    keep = set(range(33, 127)) | set(range(161, 173)) | set(range(174, 256))
    out, extra = [], 0
    for b in range(256):
        if b in keep:
            out.append(chr(b))
        else:
            out.append(chr(256 + extra))
            extra += 1
    return out


@pytest.fixture(scope="module")
def owlvit_dir(tmp_path_factory) -> Path:
    from transformers import (
        CLIPTokenizer,
        OwlViTConfig,
        OwlViTForObjectDetection,
        OwlViTImageProcessor,
        OwlViTProcessor,
    )

    path = tmp_path_factory.mktemp("owlvit")
    # A tiny CLIP BPE vocabulary: every byte, alone and word-final, plus merges for our prompts.
    alphabet = _byte_alphabet()
    vocab = {c: i for i, c in enumerate(alphabet + [c + "</w>" for c in alphabet])}
    merges = []
    for word in {w for p in PROMPTS for w in p.split()}:
        part = word[0]
        for ch in word[1:-1]:
            merges.append(f"{part} {ch}")
            part += ch
            vocab.setdefault(part, len(vocab))
        merges.append(f"{part} {word[-1]}</w>")
        vocab.setdefault(word + "</w>", len(vocab))
    vocab["<|startoftext|>"] = len(vocab)
    vocab["<|endoftext|>"] = len(vocab)  # the highest id: OWL-ViT pools text at the argmax id
    (path / "vocab.json").write_text(json.dumps(vocab))
    (path / "merges.txt").write_text("#version: 0.2\n" + "\n".join(merges) + "\n")
    tokenizer = CLIPTokenizer(str(path / "vocab.json"), str(path / "merges.txt"))
    config = OwlViTConfig(
        text_config=dict(hidden_size=16, num_hidden_layers=1, num_attention_heads=2, intermediate_size=32,
                         vocab_size=len(vocab), max_position_embeddings=16,
                         bos_token_id=vocab["<|startoftext|>"], eos_token_id=vocab["<|endoftext|>"]),
        vision_config=dict(hidden_size=16, num_hidden_layers=1, num_attention_heads=2, intermediate_size=32,
                           image_size=64, patch_size=16),
        projection_dim=16,
    )
    torch.manual_seed(0)
    OwlViTForObjectDetection(config).save_pretrained(path)
    image_processor = OwlViTImageProcessor(size={"height": 64, "width": 64}, crop_size={"height": 64, "width": 64})
    OwlViTProcessor(image_processor=image_processor, tokenizer=tokenizer).save_pretrained(path)
    return path


def detector_config(backend: str, path: Path, **overrides) -> DetectorConfig:
    overrides.setdefault("box_threshold", 0.0)
    overrides.setdefault("text_threshold", 0.0)
    overrides.setdefault("max_box_area_frac", 1.0)
    return DetectorConfig(backend=backend, model_dir=str(path), device="cpu", **overrides)


def check_detections(detections, batch) -> None:
    assert len(detections) == len(batch)
    for det, request in zip(detections, batch):
        h, w = request.frame.shape[:2]
        assert len(det.boxes) > 0 and len(det.boxes) == len(det.scores) == len(det.labels)
        assert (det.boxes >= 0).all() and (det.boxes[:, [0, 2]] <= w).all() and (det.boxes[:, [1, 3]] <= h).all()
        assert det.chosen == [int(np.argmax(det.scores))]
        assert all(isinstance(label, str) and label for label in det.labels)


@pytest.mark.parametrize("backend", ["grounding_dino", "owlvit"])
def test_batched_inference_matches_one_image_at_a_time(backend, tiny_grounding_dino, owlvit_dir):
    path = tiny_grounding_dino if backend == "grounding_dino" else owlvit_dir
    model = build_backend(detector_config(backend, path))
    assert model.name == backend and next(model.model.parameters()).dtype == torch.float32
    check_detections(model.detect(requests()), requests())
    # One prompt per image, padded to the longest: each image's answer is its own. (Frames
    # of one size, as actors send: the processor pads smaller images, which shifts features.)
    batch = requests(same_size=True)
    together = model.detect(batch)
    for request, det in zip(batch, together):
        (alone,) = model.detect([request])
        order = np.argsort(-det.scores)
        np.testing.assert_allclose(np.sort(alone.scores)[::-1], det.scores[order], atol=1e-4)
        np.testing.assert_allclose(alone.boxes[np.argsort(-alone.scores)], det.boxes[order], atol=1e-2)
    model.close()


@pytest.mark.parametrize("backend", ["grounding_dino", "owlvit"])
def test_thresholds_box_select_and_area_filter(backend, tiny_grounding_dino, owlvit_dir):
    path = tiny_grounding_dino if backend == "grounding_dino" else owlvit_dir
    batch = requests()[:2]
    model = build_backend(detector_config(backend, path, box_select="all"))
    for det in model.detect(batch):
        areas = (det.boxes[:, 2] - det.boxes[:, 0]) * (det.boxes[:, 3] - det.boxes[:, 1])
        assert det.chosen == [i for i in range(len(det.boxes)) if areas[i] > 0] and len(det.chosen) > 1
    # the same loaded model under other settings (the backend reads its config per batch)
    model.config = dataclasses.replace(model.config, box_threshold=1.01)
    assert all(len(d.boxes) == 0 and d.chosen == [] for d in model.detect(batch))
    model.config = dataclasses.replace(model.config, box_threshold=0.0, max_box_area_frac=0.0)
    assert all(len(d.boxes) > 0 and d.chosen == [] for d in model.detect(batch))


def test_select_boxes_drops_the_gripper_sized_box_first():
    boxes = np.array([[0, 0, 100, 100], [10, 10, 30, 30], [50, 50, 60, 60]], np.float32)
    scores = np.array([0.99, 0.7, 0.8], np.float32)
    cfg = DetectorConfig(max_box_area_frac=0.8)
    assert select_boxes(boxes, scores, (100, 100), cfg) == [2]  # the full-frame box is rejected
    cfg = DetectorConfig(max_box_area_frac=0.8, box_select="all")
    assert select_boxes(boxes, scores, (100, 100), cfg) == [1, 2]
    assert select_boxes(boxes, scores, (100, 100), DetectorConfig(max_box_area_frac=1.0)) == [0]


@pytest.mark.parametrize("backend", ["grounding_dino", "owlvit"])
def test_missing_or_invalid_model_dir_says_how_to_get_weights(backend, tmp_path):
    with pytest.raises(FileNotFoundError, match=r"needs detector.model_dir.*never downloaded.*save_pretrained"):
        build_backend(DetectorConfig(backend=backend))
    with pytest.raises(FileNotFoundError, match="does not exist.*--set detector.model_dir"):
        build_backend(DetectorConfig(backend=backend, model_dir=str(tmp_path / "nowhere")))
    (tmp_path / "config.json").write_text("{}")
    with pytest.raises(FileNotFoundError, match="is not a saved transformers model.*weights"):
        build_backend(DetectorConfig(backend=backend, model_dir=str(tmp_path)))


def test_a_backend_is_built_from_the_factory_its_row_names_and_a_wrong_name_says_so():
    from protocol.config import DETECTOR_BACKENDS, BackendSpec, declare_backend

    assert build_backend(DetectorConfig(backend="oracle")).name == "oracle"
    declare_backend(BackendSpec("misnamed", "detector_service.backends.oracle:build_orakel", (),
                                needs_ground_truth=True, needs_frame=False))
    try:
        with pytest.raises(ConfigError, match="'misnamed': its factory .*build_orakel' names nothing callable"):
            build_backend(DetectorConfig(backend="misnamed"))
    finally:
        del DETECTOR_BACKENDS["misnamed"]


def test_service_refuses_to_start_without_weights():
    from detector_service import service

    config = SystemConfig(run=RunConfig(id=f"t{uuid.uuid4().hex[:8]}"),
                          detector=DetectorConfig(backend="grounding_dino", model_dir="/nonexistent/gd"))
    with pytest.raises(ConfigError, match="cannot start the grounding_dino backend: detector.model_dir '/nonexistent/gd' does not exist"):
        service.main(config)  # a ConfigError: the CLI and the launcher exit EXIT_CONFIG, never retry


def test_grounding_dino_serves_over_zenoh(tiny_grounding_dino, detector_thread, peer_session):
    from actors.masks.client import MaskClient, wait_for_service

    config, _ = detector_thread(private_config(
        detector=detector_config("grounding_dino", tiny_grounding_dino, max_wait_ms=50.0)))
    session = peer_session(config)
    assert wait_for_service(session, config.run.id, timeout_s=60)
    client = MaskClient(session, config.run.id, timeout_s=30.0, frame_encoding="png")
    for request in requests():
        request.run_id = config.run.id
        client.request(request.env_id, request)
    replies: list[MaskReply] = [client.wait(env, 30.0) for env in range(3)]
    assert all(r is not None and r.ok and r.backend == "grounding_dino" for r in replies), replies
    assert max(r.batch_size for r in replies) > 1
    assert replies[1].frame_size == [120, 160] and len(replies[1].chosen) == 1
