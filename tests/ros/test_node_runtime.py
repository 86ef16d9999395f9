"""node_runtime: the shutdown deadline that keeps a hung node from holding its launcher; the
nice value of background nodes."""

import os
import subprocess
import sys
import textwrap
import time

import pytest

from nis_slam_ros.node_runtime import EXIT_STOPPED_LATE

HUNG = textwrap.dedent("""
    import logging, threading
    from nis_slam_ros.node_runtime import stop_by_deadline

    def callback_that_never_returns():
        threading.Event().wait()

    threading.Thread(target=callback_that_never_returns, name="stuck-callback").start()  # not a daemon
    stop_by_deadline(0.5, logging.getLogger("probe"))
    # main returns here: interpreter exit joins the stuck thread for ever without the deadline
""")


def test_a_shutdown_that_hangs_ends_at_the_deadline_with_every_stack_logged():
    t0 = time.monotonic()
    run = subprocess.run([sys.executable, "-c", HUNG], capture_output=True, text=True, timeout=30)
    assert run.returncode == EXIT_STOPPED_LATE, run.stderr
    assert time.monotonic() - t0 < 15.0
    assert "shutdown did not finish within 0.5 s" in run.stderr
    assert "callback_that_never_returns" in run.stderr  # the stuck thread's stack, for whoever reads the log


def test_a_shutdown_that_finishes_keeps_its_own_exit_status():
    quick = "from nis_slam_ros.node_runtime import stop_by_deadline\nimport logging, sys\n" \
            "stop_by_deadline(5.0, logging.getLogger('probe'))\nsys.exit(0)\n"
    run = subprocess.run([sys.executable, "-c", quick], capture_output=True, text=True, timeout=30)
    assert run.returncode == 0, run.stderr


def test_lower_priority_applies_to_the_threads_a_node_starts_afterwards():
    probe = textwrap.dedent("""
        import logging, os, threading
        from nis_slam_ros.node_runtime import lower_priority
        before = os.getpriority(os.PRIO_PROCESS, 0)
        lower_priority(3, logging.getLogger("probe"))
        seen = []
        t = threading.Thread(target=lambda: seen.append(os.getpriority(os.PRIO_PROCESS, 0)))
        t.start(); t.join()
        print(before, os.getpriority(os.PRIO_PROCESS, 0), seen[0])
    """)
    run = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=30)
    before, main, worker = map(int, run.stdout.split())
    assert main == worker == min(19, before + 3), run.stderr


@pytest.mark.skipif(not os.path.isfile("/proc/self/autogroup"), reason="kernel without scheduling autogroups")
def test_a_node_leading_its_own_session_lowers_its_scheduling_group_too():
    """As nis-slam-launch starts them (one session each), a thread's nice value does not weigh
    against another session's threads: the group's must change; a node in a shared session
    leaves the group alone."""
    probe = textwrap.dedent("""
        import logging, os
        from nis_slam_ros.node_runtime import lower_priority
        lower_priority(4, logging.getLogger("probe"))
        group = open("/proc/self/autogroup").read().split()  # empty in the root (init's) group
        print(os.getpriority(os.PRIO_PROCESS, 0), group[-1] if group else 0)
    """)
    own = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=30,
                         start_new_session=True)
    shared = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=30)
    thread_nice, group_nice = map(int, own.stdout.split())
    assert group_nice == thread_nice >= 4, own.stderr
    parent_group = int((open("/proc/self/autogroup").read().split() or ["0"])[-1])
    assert int(shared.stdout.split()[1]) == parent_group, shared.stderr
