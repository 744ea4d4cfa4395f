"""pose_node/executor.py: a callback queued on a busy thread pool is handed to it once, not again and again.

The setup: one pool thread kept busy by slow callbacks, the others waiting in the pool's queue, and
the executor looking for work every few milliseconds (in the node, every arriving message wakes it).
rclpy's MultiThreadedExecutor (the pinned 7.1) hands each waiting callback to the pool again on every
look, for as long as it waits (the busy loop that starved the node's worker); NodeExecutor hands each
one over once. Both run every callback once.
"""

from __future__ import annotations

import threading
import time

import pytest

rclpy = pytest.importorskip("rclpy")

from rclpy.callback_groups import ReentrantCallbackGroup  # noqa: E402
from rclpy.context import Context  # noqa: E402
from rclpy.executors import MultiThreadedExecutor  # noqa: E402
from std_msgs.msg import String  # noqa: E402

from pose_node.executor import NodeExecutor  # noqa: E402

pytestmark = pytest.mark.filterwarnings("ignore:MultiThreadedExecutor is used with a single thread")

SLOW_S = 0.3  # each callback's time: the others wait in the pool's queue meanwhile
MESSAGES = 4
LOOK_S = 0.002


def handed_to_pool(executor_class) -> tuple[int, list[str]]:
    """How many times the executor gave the pool a callback while MESSAGES slow ones ran, and what they got."""
    ctx = Context()
    rclpy.init(context=ctx)
    try:
        node = rclpy.create_node("executor_test", context=ctx)
        got: list[str] = []

        def slow(msg):
            time.sleep(SLOW_S)
            got.append(msg.data)

        node.create_subscription(String, "busy", slow, 10, callback_group=ReentrantCallbackGroup())
        pub = node.create_publisher(String, "busy", 10)
        ex = executor_class(num_threads=1, context=ctx)
        ex.add_node(node)
        submitted = [0]
        submit = ex._executor.submit

        def counting(fn, *args, **kwargs):
            submitted[0] += 1
            return submit(fn, *args, **kwargs)

        ex._executor.submit = counting
        stop = threading.Event()

        def spin():  # a look for work every LOOK_S at least, as messages arriving on other topics would cause
            while not stop.is_set():
                ex.spin_once(timeout_sec=LOOK_S)

        spinner = threading.Thread(target=spin, daemon=True)
        spinner.start()
        deadline = time.monotonic() + 10
        while not pub.get_subscription_count() and time.monotonic() < deadline:
            time.sleep(0.01)
        for i in range(MESSAGES):
            pub.publish(String(data=str(i)))
        deadline = time.monotonic() + MESSAGES * SLOW_S + 5
        while len(got) < MESSAGES and time.monotonic() < deadline:
            time.sleep(0.05)
        stop.set()
        spinner.join(timeout=5)
        ex.shutdown(timeout_sec=1)
        node.destroy_node()
        return submitted[0], got
    finally:
        rclpy.shutdown(context=ctx)


def test_a_queued_callback_is_handed_to_the_pool_once():
    n, got = handed_to_pool(NodeExecutor)
    assert sorted(got) == [str(i) for i in range(MESSAGES)]  # every callback ran, once
    assert n <= 2 * MESSAGES, f"{n} hand-overs for {MESSAGES} callbacks"


def test_rclpys_executor_hands_it_over_again_and_again():
    """The installed rclpy's behaviour that NodeExecutor exists for: when this fails, rclpy has the fix
    (issue ros2/rclpy#1452, fixed by pull request #1547) and NodeExecutor can go."""
    n, got = handed_to_pool(MultiThreadedExecutor)
    assert sorted(got) == [str(i) for i in range(MESSAGES)]
    assert n > 20 * MESSAGES, f"{n} hand-overs for {MESSAGES} callbacks"
