"""The node's telemetry publisher is rebound on its main thread (a session reopened after a
stall) while the recorder's writer thread ticks it: neither may end the other."""

from __future__ import annotations

import threading

from node_server.telemetry import NodeTelemetryPublisher
from runtime.settings import open_session, zenoh_config


def test_rebinding_while_the_writer_thread_publishes_ends_neither():
    telemetry = NodeTelemetryPublisher("t-tel", "n01", 0.0)
    failures: list[BaseException] = []
    done = threading.Event()

    def writer() -> None:
        try:
            while not done.is_set():
                telemetry.tick()
        except BaseException as exc:  # the thread's end is the test's result
            failures.append(exc)

    with open_session(zenoh_config("peer", [], []), "test") as session:
        telemetry.bind(session)
        thread = threading.Thread(target=writer)
        thread.start()
        try:
            for _ in range(300):
                telemetry.bind(session)
                if failures:
                    break
        finally:
            done.set()
            thread.join()
            telemetry.close()
    assert failures == []
    assert telemetry.sent > 0
