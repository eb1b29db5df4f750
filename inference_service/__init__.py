"""The policy inference service: one batched forward for every actor (``actors.inference = "service"``)."""
