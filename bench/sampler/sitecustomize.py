"""A bench-only sampling profiler for a mission's processes (never imported by the product).

With ``PYTHONPATH=bench/sampler`` and ``PHERONET_SAMPLE_DIR=DIR`` every Python process
started afresh (``swarm-sim mission --no-prefork``) whose command line names one of
``PHERONET_SAMPLE_MODULES`` (default ``robot_agent,node_server``) samples the stack of every
Python thread, ``PHERONET_SAMPLE_HZ`` times a second (default 200), each stack weighted by
the thread's CPU time since the previous sample (``/proc/self/task/TID/schedstat``); writes
``DIR/<module>-<pid>.txt`` every 5 s (``PHERONET_SAMPLE_ONLY``: comma-separated substrings,
one of which some argument must contain): the leaf functions and the functions on the stack, by
share of the CPU time.
"""

from __future__ import annotations

import os
import sys

_DIR = os.environ.get("PHERONET_SAMPLE_DIR")
_MODULES = os.environ.get("PHERONET_SAMPLE_MODULES", "robot_agent,node_server").split(",")
_argv = getattr(sys, "orig_argv", [])
_module = next((a for a in _argv if a in _MODULES), None)
_ONLY = [x for x in os.environ.get("PHERONET_SAMPLE_ONLY", "").split(",") if x]
if _ONLY and not any(o in a for o in _ONLY for a in _argv):
    _module = None
if _DIR and _module:
    import collections
    import threading
    import time
    import types

    _self_counts: collections.Counter = collections.Counter()
    _cum_counts: collections.Counter = collections.Counter()
    _thread_counts: collections.Counter = collections.Counter()
    _busy = [0, 0]  # busy samples, all samples
    _me = [0]

    def _label(code, lineno=None) -> str:
        f = code.co_filename
        for part in ("/site-packages/", "/pheronet/", "/perf2/", "/main/"):
            if part in f:
                f = f.split(part, 1)[1]
        return f"{f}:{code.co_name}" + (f":{lineno}" if lineno is not None else "")

    _last_ns: dict[int, int] = {}

    def _on_cpu_ns(tid: int) -> int:
        try:
            with open(f"/proc/self/task/{tid}/schedstat") as fh:
                return int(fh.read().split()[0])
        except (OSError, ValueError, IndexError):
            return 0

    def _sample() -> None:
        threads = {t.ident: t for t in threading.enumerate()}
        for ident, frame in sys._current_frames().items():
            if ident == _me[0]:
                continue
            t = threads.get(ident)
            tid = getattr(t, "native_id", None)
            if t is None or tid is None:
                continue
            now = _on_cpu_ns(tid)
            weight = (now - _last_ns.get(tid, now)) // 1000  # microseconds on a CPU since
            _last_ns[tid] = now
            _busy[1] += 1
            if weight <= 0:
                continue
            _busy[0] += weight
            _thread_counts[t.name] += weight
            _self_counts[_label(frame.f_code, frame.f_lineno)] += weight
            seen = set()
            f: types.FrameType | None = frame
            while f is not None:
                key = _label(f.f_code)
                if key not in seen:
                    seen.add(key)
                    _cum_counts[key] += weight
                f = f.f_back

    def _dump() -> None:
        assert _DIR is not None and _module is not None
        path = os.path.join(_DIR, f"{_module}-{os.getpid()}.txt")
        busy = max(_busy[0], 1)
        lines = [f"CPU {_busy[0] / 1e6:.2f} s over {_busy[1]} samples (weights: us)", "threads:"]
        lines += [f"  {n:6d} {100 * n / busy:5.1f}% {k}" for k, n in _thread_counts.most_common()]
        lines.append("self:")
        lines += [f"  {n:6d} {100 * n / busy:5.1f}% {k}" for k, n in _self_counts.most_common(80)]
        lines.append("cumulative:")
        lines += [f"  {n:6d} {100 * n / busy:5.1f}% {k}" for k, n in _cum_counts.most_common(150)]
        tmp = path + ".tmp"
        with open(tmp, "w") as fh:
            fh.write("\n".join(lines) + "\n")
        os.replace(tmp, path)

    def _run() -> None:
        _me[0] = threading.get_ident()
        period = 1.0 / float(os.environ.get("PHERONET_SAMPLE_HZ", "200"))
        last = time.monotonic()
        while True:
            time.sleep(period)
            _sample()
            if time.monotonic() - last > 5.0:
                last = time.monotonic()
                _dump()

    def _start() -> None:
        threading.Thread(target=_run, name="sampler", daemon=True).start()

    # Started once the interpreter has imported threading for the program itself.
    import atexit
    atexit.register(_dump)
    _start()

_THREADS = [x for x in os.environ.get("PHERONET_PROFILE_THREADS", "").split(",") if x]
if _DIR and _module and _THREADS:
    # cProfile, on each thread's own CPU clock, of the threads whose names start with one of
    # PHERONET_PROFILE_THREADS: DIR/<module>-<pid>-<thread>.prof when the thread ends.
    import cProfile
    import threading as _threading
    import time as _time

    _run_of = _threading.Thread.run

    def _profiled_run(self) -> None:
        if not any(self.name.startswith(p) for p in _THREADS):
            return _run_of(self)
        prof = cProfile.Profile(_time.thread_time)
        prof.enable()
        try:
            return _run_of(self)
        finally:
            prof.disable()
            assert _DIR is not None and _module is not None
            safe = "".join(c if c.isalnum() else "_" for c in self.name)[:40]
            prof.dump_stats(os.path.join(_DIR, f"{_module}-{os.getpid()}-{safe}.prof"))

    _threading.Thread.run = _profiled_run  # type: ignore[method-assign]
