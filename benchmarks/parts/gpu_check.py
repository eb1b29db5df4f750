"""One command for the first minutes on a CUDA machine: the detectors, the PPO update and the actor's forward.

Run it the moment a GPU machine is at hand (no downloads: every model is built from its
config with random weights, which cost what trained ones cost):

    python -m benchmarks.parts.gpu_check --out results/benchmarks          # on a CUDA machine, under 8 minutes
    python -m benchmarks.parts.gpu_check --tiny --out /tmp/gpu_check       # anywhere, seconds: tiny models, the CPU

It writes ``gpu_detectors.json``, ``gpu_ppo_update.json``, ``gpu_actor_forward.json`` and
``gpu_inference_service.json``
(``record.write_json``: date, commit, CPU, and here the GPU's name) with:

- **detectors**: GroundingDINO with the Swin-T backbone (``GroundingDinoConfig()``'s
  defaults, the size of grounding-dino-tiny) and OWL-ViT B/32 (``OwlViTConfig()``), batched
  images/s at ``--detector-size`` (800 px, the frame actors send) for batch sizes 1 to 32,
  float32 and float16 autocast, one prompt per image; a batch that runs out of memory is
  recorded as such;
- **PPO update**: ``learner.ppo.ppo_update`` at 224 px with the paper's batch (8192
  samples, minibatch 64, 10 epochs; ``--ppo-steps`` to change) on CUDA, and the same on
  the CPU with a tenth of the samples (scaled up), so one file gives the ratio;
- **actor forward**: ``policy.act`` at 224 px for 1, 4 and 16 observations, CUDA against
  the CPU;
- **inference service** (``actors.inference = "service"``): the inference role on CUDA and
  on the CPU at 224 px (hidden 512), 1, 4 and 16 actors of 2 envs asking at once over
  loopback Zenoh: observations/s and each ask's round trip (``gpu_inference_service.json``).

``--tiny`` shrinks every model and image so that the whole script runs in seconds on a
CPU: ``tests/test_gpu_check.py`` runs it that way, so that it works the first time a GPU is
there.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from benchmarks.parts.ppo_update import fake_chunks
from benchmarks.record import (
    write_json,
)
from learner.ppo import assemble_batch, make_optimizer, ppo_update
from protocol.config import EnvConfig, LearnerConfig
from protocol.policy import build_policy
from protocol.spaces import action_dim, observation_shapes
from testkit.chunks import random_obs


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def timed(fn: Callable[[], Any], device: torch.device, repeats: int) -> float:
    """Median seconds of ``fn`` over ``repeats`` calls, after one warm-up call."""
    fn()
    sync(device)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        sync(device)
        times.append(time.perf_counter() - start)
    return float(np.median(times))


def detector_models(tiny: bool) -> dict[str, tuple[Any, int]]:
    """name -> (a randomly initialised model, its text length)."""
    from transformers import (
        BertConfig,
        GroundingDinoConfig,
        GroundingDinoForObjectDetection,
        OwlViTConfig,
        OwlViTForObjectDetection,
        SwinConfig,
    )

    if tiny:
        gdino = GroundingDinoConfig(
            backbone_config=SwinConfig(embed_dim=8, depths=[1, 1, 1, 1], num_heads=[1, 1, 1, 1], window_size=7,
                                       out_indices=[2, 3, 4]),
            text_config=BertConfig(hidden_size=8, num_hidden_layers=1, num_attention_heads=2, intermediate_size=16),
            d_model=32, encoder_layers=1, decoder_layers=2, encoder_attention_heads=2, decoder_attention_heads=2,
            encoder_ffn_dim=32, decoder_ffn_dim=32, num_queries=10, encoder_n_points=2, decoder_n_points=2,
            max_text_len=16)
        owl = OwlViTConfig(text_config=dict(hidden_size=16, num_hidden_layers=1, num_attention_heads=2,
                                            intermediate_size=32, max_position_embeddings=16),
                           vision_config=dict(hidden_size=16, num_hidden_layers=1, num_attention_heads=2,
                                              intermediate_size=32, image_size=64, patch_size=16),
                           projection_dim=16)
    else:
        gdino, owl = GroundingDinoConfig(), OwlViTConfig()
    torch.manual_seed(0)
    return {"grounding_dino_swin_t": (GroundingDinoForObjectDetection(gdino).eval(), 8),
            "owlvit_b32": (OwlViTForObjectDetection(owl).eval(), 16 if tiny else 16)}


def detector_figures(device: torch.device, tiny: bool, size: int, batches: list[int], repeats: int) -> dict:
    out: dict[str, Any] = {"image_size": size, "batches": batches, "models": {}}
    for name, (model, text_len) in detector_models(tiny).items():
        model.to(device)
        params = sum(p.numel() for p in model.parameters())
        rows = []
        for batch in batches:
            # OWL-ViT sees its own input size (its position embeddings fix it); GroundingDINO any size.
            side = model.config.vision_config.image_size if name.startswith("owl") else size
            pixels = torch.rand(batch, 3, side, side, device=device)
            ids = torch.randint(1000, 2000, (batch, text_len), device=device)
            inputs = {"pixel_values": pixels, "input_ids": ids, "attention_mask": torch.ones_like(ids)}
            for precision in ("float32", "float16") if device.type == "cuda" else ("float32",):
                def forward(model: Any = model, inputs: dict = inputs, half: bool = precision == "float16") -> None:
                    with torch.no_grad(), torch.autocast(device.type, dtype=torch.float16, enabled=half):
                        model(**inputs)
                try:
                    seconds = timed(forward, device, repeats)
                    rows.append({"batch": batch, "precision": precision, "input_side": side,
                                 "seconds_per_batch": seconds, "images_per_s": batch / seconds})
                except torch.cuda.OutOfMemoryError:
                    rows.append({"batch": batch, "precision": precision, "input_side": side, "out_of_memory": True})
                    torch.cuda.empty_cache()
                print(f"{name} batch {batch} {precision}: " + (f"{rows[-1]['images_per_s']:.1f} images/s"
                      if "images_per_s" in rows[-1] else "out of memory"), flush=True)
        out["models"][name] = {"parameters": params, "rows": rows}
        model.to("cpu")
    return out


def ppo_figures(devices: list[torch.device], image_size: int, steps: int, minibatch: int, epochs: int) -> dict:
    env = EnvConfig(image_size=image_size)
    cfg = dataclasses.replace(LearnerConfig(), steps_per_update=steps, minibatch_size=minibatch, epochs=epochs)
    shapes, n_actions = observation_shapes(env), action_dim(env)
    rng = np.random.default_rng(0)
    out: dict[str, Any] = {"image_size": image_size, "minibatch": minibatch, "epochs": epochs, "runs": {}}
    for device in devices:
        # The CPU gets a tenth of the samples (at least one minibatch), its time scaled up: same work per sample.
        samples = steps if device.type == "cuda" else max(minibatch * 2, steps // 10)
        chunks = fake_chunks(shapes, n_actions, samples, rng)
        torch.manual_seed(0)
        policy = build_policy(shapes, n_actions, cfg).to(device)
        optimizer = make_optimizer(policy, cfg)
        keep = [np.ones(len(c.actions), bool) for c in chunks]
        batch = assemble_batch(chunks, keep, 0, cfg.gamma, cfg.gae_lambda, device)
        start = time.perf_counter()
        ppo_update(policy, optimizer, batch, cfg, cfg.learning_rate, cfg.clip_range)
        sync(device)
        seconds = time.perf_counter() - start
        out["runs"][device.type] = {"samples": len(batch["actions"]) if isinstance(batch, dict) else samples,
                                    "seconds": seconds, "samples_epochs_per_s": samples * epochs / seconds,
                                    "seconds_at_full_batch": seconds * steps / samples}
        print(f"PPO update {device.type}: {seconds:.2f} s for {samples} samples x {epochs} epochs", flush=True)
    if "cuda" in out["runs"] and "cpu" in out["runs"]:
        out["cuda_over_cpu"] = out["runs"]["cpu"]["seconds_at_full_batch"] / out["runs"]["cuda"]["seconds"]
    return out


def actor_figures(devices: list[torch.device], image_size: int, batches: list[int], repeats: int) -> dict:
    env = EnvConfig(image_size=image_size)
    shapes, n_actions = observation_shapes(env), action_dim(env)
    rng = np.random.default_rng(0)
    out: dict[str, Any] = {"image_size": image_size, "rows": []}
    for device in devices:
        torch.manual_seed(0)
        policy = build_policy(shapes, n_actions, LearnerConfig()).to(device).eval()
        for n in batches:
            obs = random_obs(shapes, n, rng)
            seconds = timed(lambda policy=policy, obs=obs: policy.act(obs, deterministic=False), device, repeats)
            out["rows"].append({"device": device.type, "observations": n, "ms_per_call": 1000 * seconds,
                                "ms_per_observation": 1000 * seconds / n})
            print(f"actor forward {device.type}, {n} obs: {1000 * seconds:.2f} ms", flush=True)
    return out


def inference_figures(devices: list[torch.device], image_size: int, hidden: int, clients: list[int], envs: int,
                      requests: int) -> dict:
    """The inference role (``inference_service``) on each device, on a private loopback Zenoh:
    ``n`` actors' clients at once, each asking ``requests`` times for ``envs`` observations;
    observations/s, the forward's batch and each ask's round trip (median, p95)."""
    import contextlib
    import threading

    from actors.policy_client import InferenceClient
    from inference_service import service
    from learner.exchange import WeightsServer
    from protocol.config import InferenceConfig
    from protocol.config_loading import with_settings
    from protocol.session import open_session
    from testkit.loopback import peer_of, private_config

    env, learner = EnvConfig(image_size=image_size), dataclasses.replace(LearnerConfig(), hidden=hidden)
    shapes, n_actions = observation_shapes(env), action_dim(env)
    rng = np.random.default_rng(0)
    out: dict[str, Any] = {"image_size": image_size, "hidden": hidden, "envs_per_actor": envs, "rows": []}
    for device in devices:
        config = with_settings(private_config(env=env, learner=learner, inference=InferenceConfig(device=str(device))),
                               {"actors.inference": "service", "run.log_level": "WARNING"})
        hub = open_session(config.zenoh)
        weights = WeightsServer(hub, config.run.id, learner_id="gpu-check")
        torch.manual_seed(0)
        weights.publish(build_policy(shapes, n_actions, learner), 0)
        stop = threading.Event()
        serving = threading.Thread(target=service.main, args=(dataclasses.replace(config, zenoh=peer_of(config)), stop),
                                   daemon=True)
        serving.start()
        try:
            for n in clients:
                actors = [InferenceClient(hub, config.run.id, i, f"actor{i}", 30.0, threading.Event(),
                                          contextlib.nullcontext) for i in range(n)]
                if not actors[0].wait_for_service(lambda _: None, 120):
                    raise RuntimeError(f"the inference service on {device} never came up")
                obs = random_obs(shapes, envs, rng)
                for client in actors:
                    client.act(obs, False)  # warm-up: the first forward, the first round trip

                def ask(client: InferenceClient, obs: dict) -> None:
                    for _ in range(requests):
                        client.act(obs, False)

                threads = [threading.Thread(target=ask, args=(c, obs)) for c in actors]
                start = time.perf_counter()
                for thread in threads:
                    thread.start()
                for thread in threads:
                    thread.join()
                seconds = time.perf_counter() - start
                waits = [ms for c in actors for ms in list(c.latencies_ms)[1:]]
                out["rows"].append({"device": device.type, "actors": n, "observations_per_s": n * requests * envs / seconds,
                                    "round_trip_p50_ms": float(np.percentile(waits, 50)),
                                    "round_trip_p95_ms": float(np.percentile(waits, 95))})
                print(f"inference service {device.type}, {n} actors x {envs} envs: "
                      f"{out['rows'][-1]['observations_per_s']:.0f} obs/s, round trip p50 "
                      f"{out['rows'][-1]['round_trip_p50_ms']:.1f} ms", flush=True)
                for client in actors:
                    client.close()
        finally:
            stop.set()
            serving.join(15)
            weights.close()
            hub.close()
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results/benchmarks", help="directory for the gpu_*.json files")
    parser.add_argument("--tiny", action="store_true", help="tiny models and images, any device: a check that it runs")
    parser.add_argument("--detector-size", type=int, default=800)
    parser.add_argument("--ppo-steps", type=int, default=8192)
    args = parser.parse_args(argv)
    os.environ.setdefault("MUJOCO_GL", "egl")
    cuda = torch.cuda.is_available()
    if not cuda and not args.tiny:
        print("no CUDA GPU here (torch.cuda.is_available() is False): run it on a GPU machine, or with --tiny",
              file=sys.stderr)
        return 2
    devices = [torch.device("cuda"), torch.device("cpu")] if cuda else [torch.device("cpu")]
    gpu = torch.cuda.get_device_name(0) if cuda else None
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    tiny = args.tiny
    size = 224 if tiny else args.detector_size
    batches = [1, 2] if tiny else [1, 2, 4, 8, 16, 32]
    started = time.perf_counter()
    figures = detector_figures(devices[0], tiny, size, batches, 1 if tiny else 5)
    write_json(out / "gpu_detectors.json", "gpu_detectors", {"gpu": gpu, "tiny": tiny, **figures})
    image = 48 if tiny else 224
    ppo = ppo_figures(devices, image, 256 if tiny else args.ppo_steps, 64, 1 if tiny else 10)
    write_json(out / "gpu_ppo_update.json", "gpu_ppo_update", {"gpu": gpu, "tiny": tiny, **ppo})
    actor = actor_figures(devices, image, [1, 4] if tiny else [1, 4, 16], 2 if tiny else 50)
    write_json(out / "gpu_actor_forward.json", "gpu_actor_forward", {"gpu": gpu, "tiny": tiny, **actor})
    inference = inference_figures(devices, image, 32 if tiny else 512, [1, 4] if tiny else [1, 4, 16], 2,
                                  3 if tiny else 50)
    write_json(out / "gpu_inference_service.json", "gpu_inference_service", {"gpu": gpu, "tiny": tiny, **inference})
    print(f"wrote {out}/gpu_detectors.json, gpu_ppo_update.json, gpu_actor_forward.json, gpu_inference_service.json in "
          f"{time.perf_counter() - started:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
