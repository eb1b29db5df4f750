"""protocol.session's callbacks run on Zenoh's own threads: ``subscribe``'s, so a flood holds
back its sender instead of queuing in the receiving process (the soak's bursts of bad messages
left each actor 40-50 MB larger through zenoh-python's default callback queue); ``get``'s, so a
query does not start a Python thread of its own (0.4 ms of CPU per mask request); and
``declare_queryable``'s."""

from __future__ import annotations

import queue
import threading

from protocol.session import declare_queryable, get, open_session, subscribe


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


def test_gets_reuse_zenohs_threads_and_queries_run_in_place(loopback_config, peer_session):
    server = open_session(loopback_config.zenoh)
    client = peer_session(loopback_config)
    query_threads: queue.Queue[threading.Thread] = queue.Queue()

    def answer(query) -> None:
        query_threads.put(threading.current_thread())
        query.reply("test/get", b"answer")

    queryable = declare_queryable(server, "test/get", answer)
    try:
        reply_threads: set[int] = set()
        answers: queue.Queue[bytes] = queue.Queue()
        finished = threading.Semaphore(0)

        def on_reply(reply) -> None:
            reply_threads.add(threading.get_native_id())
            if reply.ok is not None:
                answers.put(reply.ok.payload.to_bytes())

        for _ in range(100):  # until the queryable has reached the client (a get without one ends at once)
            get(client, "test/get", on_reply, finished.release, timeout=1.0)
            assert finished.acquire(timeout=5.0)
            if not answers.empty():
                break
            threading.Event().wait(0.05)
        assert answers.get_nowait() == b"answer"
        reply_threads.clear()
        for _ in range(40):
            get(client, "test/get", on_reply, finished.release, payload=b"q", timeout=1.0)
            assert finished.acquire(timeout=5.0), "every get ends with its done callback"
        assert answers.qsize() >= 40
        # zenoh-python's default handler starts a thread per get: 40 distinct ones here.
        assert len(reply_threads) <= 4, f"{len(reply_threads)} threads ran 40 gets' callbacks"
        assert isinstance(query_threads.get(timeout=1.0), threading._DummyThread)
    finally:
        queryable.undeclare()
        server.close()
