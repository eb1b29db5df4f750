"""``owlvit``: OWL-ViT or OWLv2 through transformers, loaded from a local directory only.

Which of the two is read from the saved config. Each image gets its own one-query
list (its prompt). OWL scores run lower than GroundingDINO's: set
``detector.box_threshold`` to about 0.1 for the released checkpoints. The area filter
and ``box_select`` work as for the other backends. OWLv2 pads frames to a square, so
its boxes are exact for the square frames the actors send.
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


class OwlVitBackend(TransformersBackend):
    name = "owlvit"

    def __init__(self, config: DetectorConfig):
        # A missing model is said at once, before the imports, which take many seconds.
        model_dir(config, "google/owlvit-base-patch32 or google/owlv2-base-patch16-ensemble")
        import torch
        from transformers import AutoModelForZeroShotObjectDetection

        self.torch = torch
        self.config = config
        self.processor, model, self.device, self.dtype = load_local_model(
            config, "google/owlvit-base-patch32 or google/owlv2-base-patch16-ensemble",
            AutoModelForZeroShotObjectDetection)
        if model.config.model_type not in ("owlvit", "owlv2"):
            raise ValueError(f"{config.model_dir} holds a {model.config.model_type!r} model; "
                             "the owlvit backend needs OWL-ViT or OWLv2")
        self.model = model
        self.max_text_len = model.config.text_config.max_position_embeddings

    def detect(self, batch: list[MaskRequest]) -> list[Detection]:
        queries = [[r.prompt.strip()] for r in batch]
        inputs = self.processor(
            text=queries, images=[r.frame for r in batch], return_tensors="pt",
            padding="max_length", truncation=True, max_length=self.max_text_len,
        )
        inputs = {k: v.to(self.device) for k, v in inputs.items()}
        inputs["pixel_values"] = inputs["pixel_values"].to(self.dtype)
        with self.torch.inference_mode():
            outputs: Any = self.model(**inputs)
        outputs.logits = outputs.logits.float()
        outputs.pred_boxes = outputs.pred_boxes.float()
        sizes = [tuple(r.frame.shape[:2]) for r in batch]
        results = self.processor.post_process_grounded_object_detection(
            outputs, threshold=self.config.box_threshold, target_sizes=sizes, text_labels=queries,
        )
        return [to_detection(res, size, r.prompt, self.config) for res, size, r in zip(results, sizes, batch)]


def build_owlvit(config: DetectorConfig) -> OwlVitBackend:
    return OwlVitBackend(config)
