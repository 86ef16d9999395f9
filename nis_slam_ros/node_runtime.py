"""What the three nodes share at run time: drop counters with rate-limited log lines, the
JSON status message, the worker thread, and ``main()`` (DDS settings, rclpy, executor,
clean SIGINT/SIGTERM shutdown, exit status).

Every node keeps callbacks short (they only queue messages); the slow work runs in one worker
thread per node, so the executor keeps servicing subscriptions, services and timers.
"""

from __future__ import annotations

import ctypes
import faulthandler
import json
import logging
import os
import signal
import sys
import threading
import time
import traceback
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)


class DropCounter:
    """Thread-safe counts of dropped inputs by reason and of events. Each drop is logged as a
    warning naming the reason and its running count: the first of each reason always, then
    at most one line per reason per ``log_period`` seconds (the count says how many)."""

    def __init__(self, logger, log_period: float = 5.0):
        self._logger = logger
        self._lock = threading.Lock()
        self.drops: Counter[str] = Counter()
        self.events: Counter[str] = Counter()
        self._last_log: dict[str, float] = {}
        self.log_period = log_period

    def drop(self, reason: str, message: str, n: int = 1) -> None:
        """Count ``n`` drops for ``reason`` and log ``message`` (rate-limited)."""
        with self._lock:
            self.drops[reason] += n
            total = self.drops[reason]
            now = time.monotonic()
            due = now - self._last_log.get(reason, -1e9) >= self.log_period
            if due:
                self._last_log[reason] = now
        if due:
            self._logger.warning(f"dropped ({reason}, {total} so far): {message}")

    def count(self, name: str, n: int = 1) -> None:
        with self._lock:
            self.events[name] += n

    def note(self, name: str, message: str) -> None:
        """Count an event that is not a drop (e.g. a lost frame) with a rate-limited warning."""
        with self._lock:
            self.events[name] += 1
            total = self.events[name]
            now = time.monotonic()
            due = now - self._last_log.get(name, -1e9) >= self.log_period
            if due:
                self._last_log[name] = now
        if due:
            self._logger.warning(f"{name} ({total} so far): {message}")

    def snapshot(self) -> dict[str, dict[str, int]]:
        with self._lock:
            return {"drops": dict(self.drops), "events": dict(self.events)}


class Latency:
    """Running mean / max of a latency in milliseconds."""

    def __init__(self):
        self.n, self.total, self.max = 0, 0.0, 0.0
        self._lock = threading.Lock()

    def add(self, seconds: float) -> None:
        with self._lock:
            ms = 1e3 * seconds
            self.n += 1
            self.total += ms
            self.max = max(self.max, ms)

    def report(self) -> dict[str, float]:
        with self._lock:
            return {"n": self.n, "mean_ms": round(self.total / self.n, 2) if self.n else 0.0,
                    "max_ms": round(self.max, 2)}


class StatusReporter:
    """A node's status surface: the JSON status message on ``topics.status``, /diagnostics
    with the input watchdog (:class:`~nis_slam_ros.diagnostics.NodeDiagnostics`) and a
    progress log line every ``log_period`` s. :meth:`report` is called from the node's status
    timer with that node's fields."""

    def __init__(self, node, cfg, node_name: str):
        from std_msgs.msg import String

        from .diagnostics import NodeDiagnostics
        from .node_config import qos_profile

        self.node_name = node_name
        self.started = time.monotonic()
        self._publisher = node.create_publisher(String, cfg.topics.status.name, qos_profile(cfg.topics.status))
        self.diagnostics = NodeDiagnostics(node, cfg, node_name)
        self._logger = node.get_logger()
        self._log_period = cfg.log_period
        self._last_log = time.monotonic()

    def report(self, fields: dict[str, Any], progress: Callable[[], str]) -> None:
        """Publish ``fields`` (status + diagnostics); log ``progress()`` when one is due."""
        self._publisher.publish(status_message(self.node_name, self.started, fields))
        self.diagnostics.update(fields)
        now = time.monotonic()
        if now - self._last_log >= self._log_period:
            self._last_log = now
            self._logger.info(progress())


def status_message(node_name: str, started: float, fields: dict[str, Any]):
    """std_msgs/String holding one JSON object: node name, uptime (s) and ``fields``."""
    from std_msgs.msg import String

    body = {"node": node_name, "uptime_s": round(time.monotonic() - started, 3)} | fields
    return String(data=json.dumps(body, sort_keys=True))


class Worker:
    """One daemon thread calling ``step()`` until stopped. ``step`` returns quickly (it waits
    on its own condition with a timeout); an exception in it is logged with its traceback and
    counted, and the loop goes on (a bad input must never stop a node)."""

    def __init__(self, name: str, step: Callable[[], None], logger, counter: DropCounter):
        self._step = step
        self._logger = logger
        self._counter = counter
        self.stop_event = threading.Event()
        self.thread = threading.Thread(target=self._run, name=name, daemon=True)

    def start(self) -> None:
        self.thread.start()

    def _run(self) -> None:
        while not self.stop_event.is_set():
            try:
                self._step()
            except Exception as exc:  # noqa: BLE001 - the node reports and keeps going
                self._counter.drop("internal_error", f"{type(exc).__name__}: {exc}")
                self._logger.error("".join(traceback.format_exception(exc)))
                time.sleep(0.1)

    def stop(self, timeout: float = 10.0) -> bool:
        """Ask the loop to end and wait for it; False when it is still busy after ``timeout``."""
        self.stop_event.set()
        if self.thread.is_alive():
            self.thread.join(timeout)
        return not self.thread.is_alive()


SHUTDOWN_DEADLINE_S = 15.0  # s from the stop signal to exit; under the launcher's SIGINT grace
EXIT_STOPPED_LATE = 4  # exit status of a node whose shutdown ran into SHUTDOWN_DEADLINE_S
PARENT_PID_ENV = "NIS_SLAM_PARENT_PID"  # set by nis-slam-launch for the processes it starts
_PR_SET_PDEATHSIG = 1  # linux/prctl.h


def exit_with_parent() -> None:
    """When started by ``nis-slam-launch`` (``NIS_SLAM_PARENT_PID`` set): have the kernel send
    this process SIGTERM when the launcher dies, even by SIGKILL, so no node is orphaned.
    Call after the SIGTERM handler is installed. Linux only; elsewhere a no-op."""
    parent = os.environ.get(PARENT_PID_ENV)
    if not parent or not sys.platform.startswith("linux"):
        return
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.prctl(_PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0) != 0:
        log.warning("prctl(PR_SET_PDEATHSIG) failed (errno %d): this process outlives its launcher", ctypes.get_errno())
        return
    if str(os.getppid()) != parent:  # the launcher died before the request took effect
        os.kill(os.getpid(), signal.SIGTERM)


def stop_by_deadline(seconds: float, logger) -> None:
    """Bound the rest of this process's life, interpreter exit included, to ``seconds``: a
    callback or library thread that never returns must not hold the launcher past its SIGINT
    grace. Past the deadline every thread's stack goes to stderr (the node's log) and the
    process exits with :data:`EXIT_STOPPED_LATE`; its saved outputs were written before."""

    def watch() -> None:
        time.sleep(seconds)
        message = f"shutdown did not finish within {seconds:g} s: the stacks of all threads follow; exiting"
        try:
            logger.error(message)
        except Exception:  # noqa: BLE001 - rclpy's logging may be gone by now; the exit must happen
            print(message, file=sys.stderr)
        faulthandler.dump_traceback(file=sys.stderr, all_threads=True)
        sys.stderr.flush()
        os._exit(EXIT_STOPPED_LATE)

    threading.Thread(target=watch, name="shutdown-deadline", daemon=True).start()


AUTOGROUP = Path("/proc/self/autogroup")


def lower_priority(nice: int, logger) -> None:
    """Raise the nice value of the calling thread, and so of every thread it starts later
    (Linux keeps it per thread), by ``nice`` (0..19): background work (mapping,
    segmentation) then leaves the CPU to tracking whenever the cores are short. Call first
    in the node's constructor, before its worker, executor and inference threads exist.

    A thread's nice value only weighs against threads of its own scheduling autogroup (one
    per session where the kernel groups them, ``kernel.sched_autogroup_enabled``): a node
    that leads its own session (nis-slam-launch starts each in one) competes with the other
    nodes as a group, so it also sets its group's nice value. Nodes sharing a session (one
    ``ros2 launch``) keep the group as it is: the thread nice values order them within it."""
    if nice <= 0:
        return
    try:
        now = os.nice(nice)
    except OSError as exc:
        logger.warning(f"could not lower this node's priority by {nice}: {exc}")
        return
    group = ""
    if os.getsid(0) == os.getpid() and AUTOGROUP.is_file():
        try:
            AUTOGROUP.write_text(str(now))
            group = " (and its session's scheduling group)"
        except OSError as exc:
            logger.warning(f"could not lower the priority of this node's scheduling group to nice {now}: {exc}")
    logger.info(f"nice {now}{group}: this node yields the CPU to higher-priority processes")


def set_threads(n: int) -> None:
    """torch intra-op threads (and inter-op where still allowed) of this process."""
    import torch

    torch.set_num_threads(max(1, n))
    try:
        torch.set_num_interop_threads(1)
    except RuntimeError:  # already set, or parallel work already ran
        pass


def run_node(make_node: Callable[[], Any], argv: list[str] | None = None, executor_threads: int = 3) -> int:
    """Run one node process until SIGINT/SIGTERM: DDS settings, ``rclpy.init(argv)``,
    ``make_node()`` (a Node with ``start()`` / ``shutdown()``), an executor of
    ``executor_threads`` threads (1: a SingleThreadedExecutor).

    Executor threads contend for the GIL with the node's own worker threads, and every extra
    one hands the GIL back and forth on each message: a node whose worker is Python-bound
    and whose callbacks are short takes one thread.

    Exit status: 0 after a signal, 2 when the node could not start (bad configuration or
    input files: logged), 1 when the executor failed, :data:`EXIT_STOPPED_LATE` when the
    shutdown itself did not finish in :data:`SHUTDOWN_DEADLINE_S`."""
    from . import dds

    dds.apply_dds_environment()
    import rclpy
    from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor, SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions

    argv = sys.argv if argv is None else argv
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s: %(message)s",
                        stream=sys.stderr)
    rclpy.init(args=argv, signal_handler_options=SignalHandlerOptions.NO)
    stop = threading.Event()

    def on_signal(signum, frame) -> None:  # set from a helper thread: never block in a handler
        threading.Thread(target=stop.set, daemon=True).start()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    exit_with_parent()
    node = None
    status = 0
    try:
        try:
            node = make_node()
        except Exception as exc:  # noqa: BLE001 - a clear message and exit 2, not a traceback
            logging.getLogger("nis_slam").error("could not start: %s: %s", type(exc).__name__, exc)
            return 2
        executor = (SingleThreadedExecutor() if executor_threads <= 1
                    else MultiThreadedExecutor(num_threads=executor_threads))
        executor.add_node(node)
        failed = []

        def spin() -> None:
            try:
                executor.spin()
            except ExternalShutdownException:
                pass
            except Exception as exc:  # noqa: BLE001
                failed.append(exc)
                node.get_logger().error("executor failed: " + "".join(traceback.format_exception(exc)))
                stop.set()

        spinner = threading.Thread(target=spin, name="executor", daemon=True)
        spinner.start()
        node.start()
        node.get_logger().info("running")
        while not stop.wait(0.5):
            pass
        node.get_logger().info("shutting down")
        stop_by_deadline(SHUTDOWN_DEADLINE_S, node.get_logger())
        t0 = time.monotonic()
        node.shutdown()
        t1 = time.monotonic()
        executor.shutdown(timeout_sec=5.0)
        spinner.join(5.0)
        t2 = time.monotonic()
        node.get_logger().info(f"stopped: node {t1 - t0:.2f} s, executor {t2 - t1:.2f} s")
        status = 1 if failed else 0
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return status
