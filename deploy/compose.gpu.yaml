# With deploy/compose.yaml, on a host with an NVIDIA GPU (and the NVIDIA container toolkit):
# the learner and the detector get one GPU each (they may share one). Build the image with
# --build-arg VARIANT=gpu (CUDA build of torch, the detector extra).
#   GCRL_IMAGE=gcrl:0.1.0-gpu docker compose -f deploy/compose.yaml -f deploy/compose.gpu.yaml up -d
services:
  learner:
    deploy:
      resources:
        reservations:
          devices: [{driver: nvidia, count: 1, capabilities: [gpu]}]
  detector:
    deploy:
      resources:
        reservations:
          devices: [{driver: nvidia, count: 1, capabilities: [gpu]}]
