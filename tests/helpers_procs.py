"""Children a test starts in a session of their own (so that a signal reaches their whole
group) die with the test's process too, killed or not (``PR_SET_PDEATHSIG``, as the mission
runner's): a timed-out or interrupted pytest leaves no Dask worker, vehicle or node behind."""

from __future__ import annotations

import os

from sim.mission_procs import child_setup


def dies_with_us():
    """``preexec_fn`` for :class:`subprocess.Popen`: the child dies with this process."""
    return child_setup(os.getpid(), None)
