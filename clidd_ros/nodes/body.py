"""A node's body (:class:`NodeBody`: what it does, phase by phase) and its two bases, a plain
rclpy ``Node`` configured and activated at once or a ``LifecycleNode`` with ``managed: true``
(:func:`build_node`)."""
from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from typing import Any

from .diagnostics import Health
from .params import MANAGED_PARAMS, Param, declare_params, params_as_declared, unknown_params
from .transport import TopicTypeCheck

TYPE_CHECK_PERIOD_S = 2.0  # how often the subscriptions are checked for a topic of another type


class StartupError(RuntimeError):
    """A node cannot start with the given parameters; main() prints it and exits 2."""


class NodeBody:
    """What one node does, phase by phase; :func:`build_node` puts it on one of two bases.

    Unmanaged (the default) the node runs configure and activate in its constructor and
    refuses to start (StartupError) when they fail. With ``managed: true`` it is an rclpy
    ``LifecycleNode`` that starts unconfigured and runs each phase on its transition:

    * configure: declare the parameters (first time; afterwards their current values are
      read) and ``_load(values)``: build the core, torch work on the worker thread; a failure
      raises StartupError and leaves nothing behind, so the node stays unconfigured.
    * activate: ``_start(values)`` creates the publishers, subscriptions and timers; the ones
      it created are recorded and are all the node publishes and listens with. A timer of
      its own warns when a subscription's topic carries another message type.
    * deactivate: ``_stop()`` finishes the work in progress (what waits or arrives is dropped
      and counted), then the subscriptions, timers and publishers go.
    * cleanup: ``_unload()`` frees what ``_load`` built (the network, the worker thread).

    ``_on_set_parameters`` is called while unconfigured too: it then only checks the values,
    which the next configure applies. A body defines NODE_NAME and PARAMS; its attribute
    names must not collide with rclpy's ``Node``/``LifecycleNode`` ones.
    """

    NODE_NAME = ""
    PARAMS: Sequence[Param] = ()
    health: Health | None = None
    _body_values: dict[str, Any] | None = None  # the loaded configuration; None: unconfigured
    _body_entities: tuple[list, list, list] | None = None  # of the active state; None: inactive
    _body_callbacks = False

    def _load(self, values: dict[str, Any]) -> None:
        raise NotImplementedError

    def _start(self, values: dict[str, Any]) -> None:
        raise NotImplementedError

    def _stop(self) -> None:
        """The work in progress finishes here; new items are dropped (all entities still exist)."""

    def _unload(self) -> None:
        raise NotImplementedError

    def _on_set_parameters(self, changes):
        raise NotImplementedError

    @property
    def loaded(self) -> bool:
        return self._body_values is not None

    @property
    def active(self) -> bool:
        return self._body_entities is not None

    def configure_body(self) -> None:
        values = declare_params(self, self.PARAMS)
        if not self._body_callbacks:
            self._body_callbacks = True
            for line in unknown_params(self, self.PARAMS):
                self.get_logger().warning(line)
            self.add_pre_set_parameters_callback(
                functools.partial(params_as_declared, self.PARAMS))
            self.add_on_set_parameters_callback(self._on_set_parameters)
            after = getattr(self, "_after_set_parameters", None)
            if after is not None:
                self.add_post_set_parameters_callback(after)
        self._load(values)
        self._body_values = values

    def _entities(self) -> tuple[set, set, set]:
        return set(self.publishers), set(self.subscriptions), set(self.timers)

    def activate_body(self) -> None:
        """``_start``, recording what it created (also when it raises: deactivate_body then
        removes that again)."""
        before = self._entities()
        try:
            self._start(self._body_values)
            self.create_timer(TYPE_CHECK_PERIOD_S, TopicTypeCheck(self).check)
        finally:
            self._body_entities = tuple(list(now - then) for now, then in
                                        zip(self._entities(), before, strict=True))

    def deactivate_body(self) -> None:
        publishers, subscriptions, timers = self._body_entities
        self._body_entities = None
        # The frame in progress may still read its message's buffer, which goes with its
        # subscription: finish it first (what arrives meanwhile is dropped, counted).
        self._stop()
        for subscription in subscriptions:
            self.destroy_subscription(subscription)
        for timer in timers:
            self.destroy_timer(timer)
        for publisher in publishers:
            self.destroy_publisher(publisher)

    def cleanup_body(self) -> None:
        self._body_values = None
        self._unload()

    def teardown_body(self) -> None:
        """Back to unconfigured from any state (exit, shutdown, error)."""
        if self.active:
            self.deactivate_body()
        if self.loaded:
            self.cleanup_body()

    def close(self) -> None:
        """run_node's and the tests' shutdown protocol: deactivate and clean up what is up."""
        self.teardown_body()

    def counted(self) -> dict[str, int]:
        """The counters of the exit line (a rig node adds its cameras' own)."""
        return self.health.counters.snapshot()

    def _frame_failed(self, exc: BaseException) -> None:
        """A worker's error callback: an item cut off by shutdown (a variant timing
        interrupted, a publisher whose context is gone) is a drop, counted without a warning;
        anything else is a failure."""
        if self.context.ok():
            self.health.failed(exc)
        else:
            self.health.dropped()


@functools.cache
def _bases() -> tuple[type, type]:
    """(unmanaged, managed) node bases, made on first use (rclpy is imported lazily)."""
    from rclpy.lifecycle import LifecycleNode, TransitionCallbackReturn
    from rclpy.node import Node
    from rclpy.task import Future as RclpyFuture

    class UnmanagedNode(Node):
        finished = None  # run_node spins until SIGINT/SIGTERM

        def __init__(self, context=None, **kwargs):
            super().__init__(self.NODE_NAME, context=context, **kwargs)
            self.configure_body()
            self.activate_body()

    class ManagedNode(LifecycleNode):
        def __init__(self, context=None, **kwargs):
            super().__init__(self.NODE_NAME, context=context, **kwargs)
            self.finished = RclpyFuture()  # done after the shutdown transition: run_node returns
            self.get_logger().info("managed: unconfigured, waiting for the configure "
                                   "transition on ~/change_state")

        def _transition(self, name: str, step: Callable[[], None], on_failure=None):
            try:
                step()
            except Exception as exc:  # the reason is logged: ChangeState only says failed
                if on_failure is not None:
                    on_failure()
                self.get_logger().error(f"{name} failed: {exc}")
                return TransitionCallbackReturn.FAILURE
            self.get_logger().info(f"{name}: done")
            return TransitionCallbackReturn.SUCCESS

        def on_configure(self, state):
            return self._transition("configure", self.configure_body)

        def on_activate(self, state):
            return self._transition("activate", self.activate_body, self.deactivate_body)

        def on_deactivate(self, state):
            return self._transition("deactivate", self.deactivate_body)

        def on_cleanup(self, state):
            return self._transition("cleanup", self.cleanup_body)

        def on_shutdown(self, state):
            result = self._transition("shutdown", self.teardown_body)
            self.finished.set_result(True)
            return result

        def on_error(self, state):
            return self._transition("error processing", self.teardown_body)

    return UnmanagedNode, ManagedNode


def managed_requested(node_name: str, context, kwargs: dict[str, Any]) -> bool:
    """The ``managed`` parameter, read before the node exists (it chooses the node's base):
    from a short-lived node of the same name and arguments, so --ros-args -p,
    --params-file and parameter_overrides count as they will for the node itself."""
    from rclpy.node import Node

    probe = Node(node_name, context=context, **{**kwargs, "start_parameter_services": False,
                                                "enable_rosout": False})
    try:
        (param,) = MANAGED_PARAMS
        return bool(declare_params(probe, MANAGED_PARAMS)[param.name])
    finally:
        probe.destroy_node()


def build_node(body: type, context=None, body_kwargs: dict[str, Any] | None = None,
               **kwargs):
    """``body`` (a NodeBody) as an rclpy node in ``context``: a LifecycleNode when its
    ``managed`` parameter is true, else a Node configured and activated at once. ``kwargs``
    go to rclpy's Node, ``body_kwargs`` to the body alone."""
    base = _bases()[managed_requested(body.NODE_NAME, context, kwargs)]
    node_class = type(body.__name__, (body, base), {
        "__doc__": body.__doc__, "__module__": body.__module__, "__qualname__": body.__name__})
    return node_class(context=context, **(body_kwargs or {}), **kwargs)
