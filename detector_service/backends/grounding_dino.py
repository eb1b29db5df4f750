"""``grounding_dino``: transformers' GroundingDINO, loaded from a local directory only.

One prompt per image: the batch's prompts are tokenised together with
``padding="longest"`` and each image is matched against its own text. Boxes scoring at
least ``box_threshold`` (0.55, the paper's) whose words score ``text_threshold`` (0.25)
are kept; boxes covering more than ``max_box_area_frac`` of the frame (usually the
gripper's fingers) are dropped; the top box or all of them are drawn (``box_select``).
On CUDA the model runs in float16 when ``half_precision`` is set.
"""

from __future__ import annotations

from typing import Any

from detector_service.backends import Detection
from detector_service.backends.transformers_common import (
    TransformersBackend,
    load_local_model,
    model_dir,
    to_detection,
)
from protocol.config import DetectorConfig
from protocol.messages import MaskRequest


def grounding_prompt(prompt: str) -> str:
    """GroundingDINO was trained on lower-case phrases that end with a period."""
    text = prompt.strip().lower()
    return text if text.endswith(".") else text + "."


class GroundingDinoBackend(TransformersBackend):
    name = "grounding_dino"

    def __init__(self, config: DetectorConfig):
        # A missing model is said at once, before the imports, which take many seconds.
        model_dir(config, "IDEA-Research/grounding-dino-tiny")
        import torch
        from transformers import GroundingDinoForObjectDetection

        self.torch = torch
        self.config = config
        self.processor, self.model, self.device, self.dtype = load_local_model(
            config, "IDEA-Research/grounding-dino-tiny", GroundingDinoForObjectDetection)

    def detect(self, batch: list[MaskRequest]) -> list[Detection]:
        torch = self.torch
        inputs = self.processor(
            images=[r.frame for r in batch], text=[grounding_prompt(r.prompt) for r in batch],
            return_tensors="pt", padding="longest",
        )
        inputs = {k: v.to(self.device) for k, v in inputs.items()}
        inputs["pixel_values"] = inputs["pixel_values"].to(self.dtype)
        with torch.inference_mode():
            outputs: Any = self.model(**inputs)
        outputs.logits = outputs.logits.float()
        outputs.pred_boxes = outputs.pred_boxes.float()
        sizes = [tuple(r.frame.shape[:2]) for r in batch]
        results = self.processor.post_process_grounded_object_detection(
            outputs, inputs["input_ids"], threshold=self.config.box_threshold,
            text_threshold=self.config.text_threshold, target_sizes=sizes,
        )
        return [to_detection(res, size, r.prompt, self.config) for res, size, r in zip(results, sizes, batch)]


def build_grounding_dino(config: DetectorConfig) -> GroundingDinoBackend:
    return GroundingDinoBackend(config)
