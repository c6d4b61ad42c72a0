"""Runs real nodes over real DDS inside the test process, each in its own rclpy context.

Every node gets its own context (its own DDS participant, as if it were its own process) and
its own executor thread. Tests wait on conditions (messages received, graph matched), never
on fixed sleeps.
"""
from __future__ import annotations

import threading
import time

import rclpy
from rclpy.executors import SingleThreadedExecutor


class RosHarness:
    def __init__(self, domain_id: int):
        self.domain_id = domain_id
        self._running: list[tuple] = []

    def start(self, node_factory, **node_kwargs):
        """Create a node with ``node_factory(context=..., **node_kwargs)`` and spin it."""
        context = rclpy.Context()
        rclpy.init(context=context, domain_id=self.domain_id)
        try:
            node = node_factory(context=context, **node_kwargs)
        except BaseException:
            rclpy.try_shutdown(context=context)
            raise
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        thread = threading.Thread(target=executor.spin, daemon=True, name=node.get_name())
        thread.start()
        self._running.append((context, executor, node, thread))
        return node

    def stop(self, node) -> None:
        for entry in list(self._running):
            if entry[2] is node:
                self._running.remove(entry)
                self._stop(*entry)

    def stop_spinning(self, node) -> None:
        """Stop the node's executor, as Ctrl-C does before the node is destroyed (by ``stop``)."""
        for _, executor, running, thread in self._running:
            if running is node:
                executor.shutdown(timeout_sec=5.0)
                thread.join(timeout=5.0)

    @staticmethod
    def _stop(context, executor, node, thread) -> None:
        executor.shutdown(timeout_sec=5.0)
        thread.join(timeout=5.0)
        node.destroy_node()
        rclpy.try_shutdown(context=context)

    def shutdown(self) -> None:
        while self._running:
            self._stop(*self._running.pop())


def wait_for(predicate, timeout: float, what: str, poll: float = 0.01) -> None:
    """Wait until ``predicate()`` holds; fail naming ``what`` after ``timeout`` seconds."""
    deadline = time.monotonic() + timeout
    event = threading.Event()
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        event.wait(poll)
