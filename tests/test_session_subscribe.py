"""protocol.session.subscribe: a role's callback runs on Zenoh's own receive thread, so a
flood holds back its sender instead of queuing in the receiving process (the soak's bursts of
bad messages left each actor 40-50 MB larger through zenoh-python's default callback queue)."""

from __future__ import annotations

import queue
import threading

from protocol.session import open_session, subscribe


def test_callback_runs_on_zenohs_receive_thread_not_on_a_queue_thread(loopback_config, peer_session):
    receiver = open_session(loopback_config.zenoh)
    sender = peer_session(loopback_config)
    seen: queue.Queue[threading.Thread] = queue.Queue()
    sub = subscribe(receiver, "test/subscribe", lambda _sample: seen.put(threading.current_thread()))
    try:
        thread = None
        for _ in range(100):  # until the subscription has reached the sender
            sender.put("test/subscribe", b"x")
            try:
                thread = seen.get(timeout=0.2)
                break
            except queue.Empty:
                continue
        assert thread is not None, "no sample arrived over loopback"
        # A thread Python did not start (Zenoh's), not zenoh-python's "(pyo3-closure)" queue thread.
        assert isinstance(thread, threading._DummyThread), thread.name
    finally:
        sub.undeclare()
        receiver.close()
