"""A run with fewer actors than ``actors.count`` says still trains.

On several hosts ``actors.count`` only says what was meant: each host starts its actors by
hand. Each actor holds the chunks the learner has not trained on yet, up to its share of
two batches; sized by ``actors.count = 8`` while one actor ran, it held less than one batch
and paused, while the learner waited for that batch: a deadlock. The share now follows
the actors alive in the run, and a learner waiting for chunks says how many are alive.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

from protocol.session import free_port
from testkit.launching import ROOT, finish

# One actor of 32-step chunks, where 8 are configured and a batch is 1024 steps (32 chunks):
# the configured share would hold 4 + 8 + 2 = 14.
SETTINGS = ["env.image_size=36", "env.max_steps=40", "env.n_objects=2", "env.control='ee_delta'",
            "env.goal_mode='onehot'", "actors.envs_per_actor=1", "actors.chunk_steps=32", "actors.count=8",
            "learner.steps_per_update=1024", "learner.minibatch_size=256", "learner.epochs=1", "learner.hidden=32",
            "archive.enabled=false", "run.total_steps=1024"]


def test_one_actor_where_eight_are_configured_fills_the_learners_batch(tmp_path: Path) -> None:
    port = free_port()
    args = [str(ROOT / "deploy/configs/smoke.toml")]
    for item in SETTINGS + [f"run.id='fewer{port}'", f"run.dir='{tmp_path}'"]:
        args += ["--set", item]
    env = dict(os.environ, MUJOCO_GL="egl", PYTHONUNBUFFERED="1")

    def start(*role: str) -> subprocess.Popen:
        return subprocess.Popen([sys.executable, "-m", "deploy.cli", *role[:1], *args, *role[1:]], cwd=ROOT, env=env,
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)

    learner = start("learner", "--set", f"zenoh.listen=['tcp/127.0.0.1:{port}']")
    actor = start("actor", "--id", "0", "--connect", f"tcp/127.0.0.1:{port}")
    try:
        learner_out = finish(learner, 240)  # it stops at its budget: one update
        assert learner.returncode == 0 and "total_steps 1024 trained" in learner_out, learner_out[-3000:]
        assert "told every role of run" in learner_out, learner_out[-3000:]
        actor_out = finish(actor, 60)  # by hand the learner ends the run: the actor stops by itself
        assert actor.returncode == 0 and "Traceback" not in actor_out, actor_out[-3000:]
        assert "holds up to 70 chunks for a resend: 1 actors alive" in actor_out, actor_out[-3000:]
    finally:
        for proc in (learner, actor):
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()


def test_a_learner_waiting_for_chunks_says_how_many_actors_are_alive(tmp_path: Path) -> None:
    """Alive but sending nothing (paused: their stats say why) is not the same as none running."""
    from protocol import keys
    from protocol.config import ZenohConfig
    from protocol.session import open_session
    from testkit.poll import wait_until

    port, run_id = free_port(), f"waiting{free_port()}"
    args = [str(ROOT / "deploy/configs/smoke.toml")]
    for item in SETTINGS + [f"run.id='{run_id}'", f"run.dir='{tmp_path}'", "learner.waiting_log_s=0.5",
                            f"zenoh.listen=['tcp/127.0.0.1:{port}']"]:
        args += ["--set", item]
    log = tmp_path / "learner.log"
    learner = subprocess.Popen([sys.executable, "-m", "deploy.cli", "learner", *args], cwd=ROOT,
                               env=dict(os.environ, PYTHONUNBUFFERED="1"), stdout=open(log, "w"),
                               stderr=subprocess.STDOUT, start_new_session=True)
    session = open_session(ZenohConfig(connect=[f"tcp/127.0.0.1:{port}"], listen=[], gossip_scouting=False))
    try:
        wait_until(lambda: "(0 alive)" in log.read_text(), 60, "the learner to wait with no actor alive")
        token = session.liveliness().declare_token(keys.liveliness(run_id, "actor", "actor0"))  # alive, silent
        wait_until(lambda: "(1 alive: their stats say why they send nothing)" in log.read_text(), 60,
                 "the learner to count the silent actor")
        token.undeclare()
    finally:
        session.close()
        os.killpg(learner.pid, signal.SIGTERM)
        learner.wait(30)
    assert learner.returncode == 0, log.read_text()[-3000:]
