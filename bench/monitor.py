"""Benchmark of the monitor: its cost per tick for 25 UAVs, and its lag behind the world at
real-time pace over real Zenoh; and of live flight in one process and its dashboard.

    python bench/monitor.py [--n 25] [--seconds 20] [--skip-live]
    python bench/monitor.py --headroom [--repeat 3]   # live in one process: 25, 100, 400 UAVs
    python bench/monitor.py --paper-rrd               # the paper run's monitor.rrd (80 s)
    python bench/monitor.py --browser                 # the web viewer's lag at a run's end

1. Cost (in process): the paper scenario's messages (tools.simulation replayed by
   monitor/replay.py: 3 N + 2 messages a tick) are fed straight into a Monitor writing a .rrd;
   CPU time per tick of decoding and assembling, and of the flushes (figures, the Rerun record
   batches, the 3D poses), at the default batching (a flush every 10 ticks, poses every 5).
3. Headroom (--headroom): ``platoon sim``'s live driver (tools/live_sim.py) unpaced, 5
   simulated seconds of the paper scenario at 25, 100 and 400 UAVs, without and with the
   dashboard (monitor.rrd, as --web writes it): the work of a tick (p50, p99) against the 10 ms
   slot of real time, the headroom 1 - p99 / 10 ms, and the fastest pace p50 allows (medians of
   --repeat runs).
4. The paper run's monitor.rrd (--paper-rrd): the 80 s, 25-UAV paper scenario's messages
   through a Monitor, compacted as the monitor does at a run's end (rerun rrd optimize).
5. The web viewer's lag (--browser, needs chromium): ``platoon sim paper --pace realtime --web``
   with 25 UAVs for 20 s, headless Chromium on its URL from the start (tests/test_browser.py's
   driver); the wall time from the run's end until the |h| plot reaches its last 1.5 s.
2. Lag (live): an embedded router, ``python -m platoon.monitor`` (the real command line) and a
   publisher process that puts the same messages on the bus at 100 Hz in real time (every
   tick's messages at t0 + k dt, as the world and agents would). The monitor's own figures
   (monitor.json: lag from a tick's first message arriving to the tick being in Rerun) and its
   whole-process CPU (/proc, every thread: Zenoh's, the receiver's, Rerun's) per tick.
"""

from __future__ import annotations

import argparse
import json
import os
import pickle
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from platoon.common.router import free_port
from platoon.common.zenoh_bus import ZenohBus
from platoon.model.scenario import load_scenario
from platoon.monitor.dashboard import Dashboard, recording_id
from platoon.monitor.main import Monitor, config_from_scenario
from platoon.monitor.replay import sim_messages


def scenario(n: int, seconds: float):
    return load_scenario("paper", [f"n_uavs={n}", f"duration={seconds}"])


def cost(n: int, seconds: float, flush_ticks: int = 10) -> dict:
    sc = scenario(n, seconds)
    ticks = list(sim_messages(sc, "bench"))
    with tempfile.TemporaryDirectory() as tmp:
        cfg = config_from_scenario(sc, run="bench", out=tmp, flush_s=1e9)
        dash = Dashboard(
            n_uavs=n,
            path=Path(tmp) / "bench.rrd",
            rec_id=recording_id("run", "bench"),
            name="bench",
        )
        dash.setup()
        mon = Monitor(cfg, dash)
        t_handle = t_flush = 0.0
        n_ticks = 0
        for tm in ticks:
            c0 = time.thread_time()
            stamp = time.perf_counter()
            for key, data in tm.messages:
                mon.handle(key, data, stamp)
            c1 = time.thread_time()
            t_handle += c1 - c0
            n_ticks += 1
            if n_ticks % flush_ticks == 0:
                mon.poll(force=True)
                t_flush += time.thread_time() - c1
        c1 = time.thread_time()
        mon.finish()
        t_flush += time.thread_time() - c1
        dash.close()
        size = (Path(tmp) / "bench.rrd").stat().st_size
    k = len(ticks)
    return {
        "n_uavs": n,
        "ticks": k,
        "messages_per_tick": len(ticks[1].messages),
        "decode_ms_per_tick": 1e3 * t_handle / k,
        "flush_ms_per_tick": 1e3 * t_flush / k,
        "total_ms_per_tick": 1e3 * (t_handle + t_flush) / k,
        "rrd_MB_per_sim_s": size / 1e6 / seconds,
    }


# ---------------------------------------------------------------------------------------------
# live


def publisher(pickle_path: str, endpoint: str, dt: float) -> None:
    """The child process: put every tick's messages at t0 + k dt (real time)."""
    with open(pickle_path, "rb") as f:
        ticks = pickle.load(f)
    with ZenohBus(endpoint) as bus:
        keys = dict.fromkeys(key for _, msgs in ticks for key, _ in msgs)  # in order, once each
        pubs = {key: bus.publisher(key) for key in keys}
        time.sleep(1.0)  # declarations settle
        print("READY", flush=True)
        t0 = time.perf_counter() + 0.2
        late = 0
        for k, (_, msgs) in enumerate(ticks):
            wait = t0 + k * dt - time.perf_counter()
            if wait > 0:
                time.sleep(wait)
            else:
                late += 1
            for key, data in msgs:
                pubs[key].put(data)
        print(f"DONE late_ticks={late}", flush=True)
        time.sleep(0.5)


def _cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _spawn(*argv: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, *argv],
        env=os.environ | {"PYTHONUNBUFFERED": "1"},
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
    )


def _wait_line(proc: subprocess.Popen, prefix: str, timeout: float, log: list[str]) -> str:
    box: list[str] = []

    def read() -> None:
        for line in proc.stdout:
            log.append(line.rstrip())
            if line.startswith(prefix) and not box:
                box.append(line.strip())

    th = threading.Thread(target=read, daemon=True)
    th.start()
    deadline = time.monotonic() + timeout
    while not box and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.02)
    if not box:
        raise RuntimeError(f"no {prefix!r} from {proc.args}:\n" + "\n".join(log[-30:]))
    return box[0]


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        try:
            os.killpg(proc.pid, signal.SIGINT)
            proc.wait(10)
        except (ProcessLookupError, subprocess.TimeoutExpired):
            try:
                os.killpg(proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            proc.wait(5)


def live(n: int, seconds: float) -> dict:
    sc = scenario(n, seconds)
    run = "bench-live"
    ticks = [(tm.tick, tm.messages) for tm in sim_messages(sc, run)]
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    procs: list[subprocess.Popen] = []
    logs: dict[str, list[str]] = {"router": [], "monitor": [], "publisher": []}
    with tempfile.TemporaryDirectory() as tmp:
        pk = Path(tmp) / "ticks.pickle"
        pk.write_bytes(pickle.dumps(ticks))
        out = Path(tmp) / "run"
        try:
            router = _spawn(
                "-m", "platoon.common.router", "--listen", endpoint, "--log-level", "WARNING"
            )
            procs.append(router)
            _wait_line(router, "READY", 20, logs["router"])
            sets = [a for s in (f"n_uavs={n}", f"duration={seconds}") for a in ("--set", s)]
            mon = _spawn(
                "-m", "platoon.monitor", "--run", run, "--connect", endpoint, "--out", str(out),
                "--scenario", "paper", *sets,
            )  # fmt: skip
            procs.append(mon)
            _wait_line(mon, "READY", 60, logs["monitor"])
            pub = _spawn(__file__, "--publish", str(pk), endpoint, str(sc.dt))
            procs.append(pub)
            _wait_line(pub, "READY", 60, logs["publisher"])
            cpu0, wall0 = _cpu_s(mon.pid), time.perf_counter()
            cpu1 = cpu0
            while mon.poll() is None and time.perf_counter() - wall0 < seconds + 60:
                cpu1 = _cpu_s(mon.pid)  # the last reading before it exits
                time.sleep(0.1)
            wall = time.perf_counter() - wall0
            if mon.wait(30) != 0:
                raise RuntimeError("monitor failed:\n" + "\n".join(logs["monitor"][-30:]))
            summary = json.loads((out / "monitor.json").read_text())
        finally:
            for p in reversed(procs):
                _stop(p)
                if p.stdout:
                    p.stdout.close()
    k = summary["ticks_logged"]
    late = [ln for ln in logs["publisher"] if ln.startswith("DONE")]
    return {
        "n_uavs": n,
        "ticks": k,
        "wall_s": wall,
        "lag_ms": {q: (None if v is None else 1e3 * v) for q, v in summary["lag_s"].items()},
        "process_cpu_ms_per_tick": 1e3 * (cpu1 - cpu0) / max(k, 1),
        "main_thread_ms_per_tick": summary["cost_ms_per_tick"],
        "world_rtf_seen": summary["real_time_factor"],
        "refused": summary["refused"],
        "late": summary["late"],
        "link_drops": summary["link_drops"],
        "publisher": late[0] if late else "",
    }


def headroom(n: int, seconds: float, dashboard: bool) -> dict:
    """The live driver unpaced: its per-tick figures (tools.live_sim.Pacer.figures)."""
    from platoon.tools.live_sim import LiveOptions, fly, open_dashboard  # noqa: PLC0415

    sc = scenario(n, seconds)
    options = LiveOptions(pace=None)
    with tempfile.TemporaryDirectory() as tmp:
        dash = open_dashboard(sc, Path(tmp), None, options) if dashboard else None
        live = fly(sc, options, out=Path(tmp), dashboard=dash)
        if dash is not None:
            dash.close()
    return live.pacing


def print_headroom(repeat: int) -> None:
    import numpy as np  # noqa: PLC0415

    for n in (25, 100, 400):
        for dashboard in (False, True):
            runs = [headroom(n, 5.0, dashboard) for _ in range(repeat)]
            p50 = float(np.median([r["tick_ms"]["p50"] for r in runs]))
            p99 = float(np.median([r["tick_ms"]["p99"] for r in runs]))
            print(
                f"live in one process, {n} UAVs, {'with' if dashboard else 'no'} dashboard: tick "
                f"p50 {p50:.2f} ms, p99 {p99:.2f} ms of 10 ms at real time: headroom "
                f"{1 - p99 / 10:.0%} at p99, fastest pace {10 / p50:.1f}x (median of {repeat})",
                flush=True,
            )


def paper_rrd() -> None:
    from platoon.monitor.viewer import optimize_rrd  # noqa: PLC0415

    sc = load_scenario("paper")
    with tempfile.TemporaryDirectory() as tmp:
        cfg = config_from_scenario(sc, run="bench", out=tmp, flush_s=1e9)
        path = Path(tmp) / "monitor.rrd"
        dash = Dashboard(
            n_uavs=sc.n_uavs, path=path, rec_id=recording_id("run", "bench"), name="bench",
            plot_every=cfg.plot_every, duration=sc.duration, detail_every=2 * cfg.pose_every,
        )  # fmt: skip
        dash.setup()
        mon = Monitor(cfg, dash)
        for k, tm in enumerate(sim_messages(sc, "bench")):
            stamp = time.perf_counter()
            for key, data in tm.messages:
                mon.handle(key, data, stamp)
            if k % 10 == 9:
                mon.poll(force=True)
        mon.finish()
        dash.close()
        raw = path.stat().st_size
        optimize_rrd(path)
        size = path.stat().st_size
        print(
            f"paper run ({sc.n_uavs} UAVs, {sc.duration:g} s): monitor.rrd {size / 1e6:.1f} MB "
            f"compacted ({raw / 1e6:.1f} MB as written)"
        )


def browser_lag() -> None:
    """The web viewer's lag at the end of a live 25-UAV run (tests/test_browser.py's test,
    which prints it)."""
    root = Path(__file__).resolve().parents[1]
    done = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-s", "-p", "no:cacheprovider",
         "tests/test_browser.py::test_the_web_viewer_keeps_up_with_a_live_flight_of_25_uavs"],
        cwd=root, capture_output=True, text=True,
    )  # fmt: skip
    figures = [ln for ln in done.stdout.splitlines() if "FIGURES" in ln]
    print(figures[0] if figures else f"no figure (the test failed):\n{done.stdout[-3000:]}")


def main() -> None:
    if len(sys.argv) > 1 and sys.argv[1] == "--publish":
        publisher(sys.argv[2], sys.argv[3], float(sys.argv[4]))
        return
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--n", type=int, default=25)
    p.add_argument("--seconds", type=float, default=20.0, help="simulated seconds")
    p.add_argument("--skip-live", action="store_true", help="only the in-process cost")
    p.add_argument("--headroom", action="store_true", help="live in one process, 25-400 UAVs")
    p.add_argument("--repeat", type=int, default=3, help="runs per --headroom figure")
    p.add_argument("--paper-rrd", action="store_true", help="the paper run's monitor.rrd size")
    p.add_argument("--browser", action="store_true", help="the web viewer's lag (chromium)")
    args = p.parse_args()
    if args.headroom or args.paper_rrd or args.browser:
        if args.headroom:
            print_headroom(args.repeat)
        if args.paper_rrd:
            paper_rrd()
        if args.browser:
            browser_lag()
        return
    c = cost(args.n, min(args.seconds, 10.0))
    print(
        f"cost, {c['n_uavs']} UAVs, {c['ticks']} ticks, {c['messages_per_tick']} messages/tick: "
        f"decode+assemble {c['decode_ms_per_tick']:.3f} ms/tick, flush (figures, Rerun, poses) "
        f"{c['flush_ms_per_tick']:.3f} ms/tick, total {c['total_ms_per_tick']:.3f} ms/tick "
        f"({c['total_ms_per_tick'] / 10:.1%} of a core at 100 Hz); "
        f".rrd {c['rrd_MB_per_sim_s']:.2f} MB per simulated s"
    )
    if args.skip_live:
        return
    r = live(args.n, args.seconds)
    lag = r["lag_ms"]
    print(
        f"live, {r['n_uavs']} UAVs at 100 Hz real time over Zenoh, {r['ticks']} ticks in "
        f"{r['wall_s']:.1f} s: lag p50 {lag['p50']:.1f} ms, p95 {lag['p95']:.1f} ms, "
        f"p99 {lag['p99']:.1f} ms, max {lag['max']:.1f} ms; monitor process CPU "
        f"{r['process_cpu_ms_per_tick']:.2f} ms/tick "
        f"(main thread {r['main_thread_ms_per_tick']:.2f}); "
        f"world real-time factor seen {r['world_rtf_seen']:.3f}; refused {r['refused']}, late "
        f"{r['late']}, link drops {r['link_drops']}; publisher {r['publisher']}"
    )


if __name__ == "__main__":
    main()
