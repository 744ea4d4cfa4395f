"""How pose_node is spun: rclpy's MultiThreadedExecutor without its busy loops.

The rclpy executor of Jazzy (7.1) is Python: every time it looks for work it builds a wait set of
the node's entities, waits, and hands out what is ready. Two things made it loop without waiting,
holding the GIL that the node's worker needs for its many small torch calls. On 2 cores the node fell
from ~19 to 1-7 processed frames/s of a 30 Hz camera in about half the runs, and stayed there for the
whole run (docs/node.md has the figures):

1. **Queued tasks handed out again.** It first hands out every task that has not started and is not
   done (so that a coroutine that awaited something is resumed). In the multi-threaded executor a
   task handed out has only been queued on the thread pool: until a pool thread starts it, each look
   for work finds it again, queues it again and returns without waiting: up to 3,800 hand-outs a
   second for 90 messages (upstream: issue ros2/rclpy#1452, fixed by pull request #1547 after
   Jazzy's 7.1). ``NodeExecutor`` counts a callback's task as running from the moment it is handed
   to the pool.
2. **Event handlers that keep the wait from blocking.** rclpy gives every publisher and subscription
   default event handlers (a warning on an incompatible QoS or type), each a waitable in every wait
   set. With them on the image subscriptions, the wait returned at once with nothing ready 400-4,500
   times a second; without them, about 30. And 66 of
   them, one pair per publisher, were most of what the executor visits on every wake-up. pose_node
   creates its publishers and subscriptions without them
   (``no_events_publisher``, ``no_events_subscription``): what is lost is rclpy's log line about an
   incompatible QoS (the inputs are best effort and volatile, compatible with any publisher) or type.

A third loop of the same kind is avoided in node.py: the inputs' callbacks are in a reentrant group,
since a callback refused by a busy mutually exclusive group is handed out again at once.
"""

from __future__ import annotations

from rclpy.event_handler import PublisherEventCallbacks, SubscriptionEventCallbacks
from rclpy.executors import MultiThreadedExecutor
from rclpy.task import Task


def no_events_publisher() -> dict:
    """Keyword arguments of ``create_publisher`` for a publisher without rclpy's default event handlers."""
    return {"event_callbacks": PublisherEventCallbacks(use_default_callbacks=False)}


def no_events_subscription() -> dict:
    """Keyword arguments of ``create_subscription`` for a subscription without rclpy's default event handlers."""
    return {"event_callbacks": SubscriptionEventCallbacks(use_default_callbacks=False)}


class _Handler(Task):
    """A callback's task, counted as executing while it waits in the pool's queue."""

    _queued = False

    def executing(self) -> bool:
        return self._queued or super().executing()

    def __call__(self):
        self._queued = False
        super().__call__()


class NodeExecutor(MultiThreadedExecutor):
    """MultiThreadedExecutor whose tasks queued on the pool are not handed out again (module docstring, 1).

    Once a pool thread has started a task it is as rclpy made it: a coroutine that awaits is resumed as
    before. Callback groups, futures and shutdown are rclpy's."""

    def _make_handler(self, entity, node, take_from_wait_list) -> Task:
        task = super()._make_handler(entity, node, take_from_wait_list)
        # every handler made here is handed out once and queued on the pool (MultiThreadedExecutor._spin_once_impl)
        task.__class__ = _Handler
        task._queued = True
        return task
