"""Benchmark of the wire codec: median microseconds per encode and per decode of each message
type, and of a batch of VnfMsgs (what an agent that runs ahead sends in one wake).

    python bench/wire.py [--repeat 31] [--number 2000] [--batch 8]

Each repetition times ``number`` calls of every case; the table shows the median over the
repetitions. :func:`compare` takes several codec modules with the API of platoon.common.wire
and interleaves them call by call of the same case, so that the machine's load hits them alike.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable
from types import ModuleType
from typing import Any

import numpy as np
from platoon.common import wire
from platoon.model.so3 import rot_z


def samples(w: ModuleType, batch: int) -> dict[str, Any]:
    """One message of each type of codec ``w`` (and a run of ``batch`` VnfMsgs), by label."""
    vnf = {
        "j": 3,
        "tick": 12345,
        "t": 123.45,
        "p": np.array([100.0, -20.5, -50.25]),
        "R": rot_z(0.3),
        "s": 15.0,
        "s_dot": 0.01,
        "w": np.array([0.01, -0.02, 0.3]),
        "w_dot": np.array([1e-3, 2e-3, -3e-3]),
        "s_ddot": -0.5,
        "u_LI": 0.02,
        "theta": -0.001,
    }
    return {
        "VnfMsg": w.VnfMsg(**vnf),
        "UavStateMsg": w.UavStateMsg(
            j=25,
            tick=77,
            t=0.77,
            p=np.array([1.0, 2.0, -100.0]),
            R=rot_z(-1.2),
            p_dot=np.array([15.0, 0.1, -0.2]),
            p_ddot=np.array([0.0, 0.3, 0.01]),
            f_t=12.5,
            v_w=np.array([1.0, -0.5, 0.0]),
            v_w_dot=np.zeros(3),
        ),
        "UavCmdMsg": w.UavCmdMsg(j=1, tick=77, f_t_dot=-3.25, omega_B=np.array([0.1, -0.2, 0.3])),
        "LeaderCmdMsg": w.LeaderCmdMsg(
            tick=7, t=0.07, u=np.array([0.0, 0.5, -0.5]), u_dot=np.array([1.0, 0.0, 0.0])
        ),
        "EventMsg": w.EventMsg(
            tick=9, t=0.09, source="agent/7", kind="deadline-miss", detail="2 ticks late"
        ),
        "TickMsg": w.TickMsg(tick=77, t=0.77),
        f"batch of {batch} VnfMsg": [
            w.VnfMsg(**(vnf | {"tick": vnf["tick"] + i})) for i in range(batch)
        ],
    }


def cases(w: ModuleType, batch: int) -> dict[str, tuple[Callable[[], Any], Callable[[], Any]]]:
    """(encode, decode) of each sample as it is called on the hot path, by label."""
    out = {}
    for label, msg in samples(w, batch).items():
        if isinstance(msg, list):
            data, cls = w.encode_batch(msg), type(msg[0])
            out[label] = (
                lambda msg=msg: w.encode_batch(msg),
                lambda data=data, cls=cls: w.decode_many(data, cls),
            )
        else:
            data, cls = w.encode(msg), type(msg)
            out[label] = (
                lambda msg=msg: w.encode(msg),
                lambda data=data, cls=cls: w.decode(data, cls),
            )
    return out


def per_call_us(fn: Callable[[], Any], number: int) -> float:
    t0 = time.perf_counter()
    for _ in range(number):
        fn()
    return (time.perf_counter() - t0) / number * 1e6


def compare(codecs: dict[str, ModuleType], repeat: int, number: int, batch: int) -> None:
    """Print the median us per call of every case for every codec, timed interleaved."""
    by_codec = {name: cases(w, batch) for name, w in codecs.items()}
    labels = list(next(iter(by_codec.values())))
    times: dict[tuple[str, str, str], list[float]] = {}
    names = list(codecs)
    for r in range(repeat):
        for label in labels:
            for i, op in enumerate(("encode", "decode")):
                for name in names[r % len(names) :] + names[: r % len(names)]:  # rotate the order
                    fn = by_codec[name][label][i]
                    times.setdefault((label, op, name), []).append(per_call_us(fn, number))
    head = "".join(f" {f'{op} {name}':>14}" for op in ("encode", "decode") for name in names)
    print(f"median us per call over {repeat} x {number} calls")
    print(f"{'case':22}{head}")
    for label in labels:
        row = "".join(
            f" {statistics.median(times[label, op, name]):14.2f}"
            for op in ("encode", "decode")
            for name in names
        )
        print(f"{label:22}{row}")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--repeat", type=int, default=31)
    p.add_argument("--number", type=int, default=2000, help="calls per case and repetition")
    p.add_argument("--batch", type=int, default=8, help="VnfMsgs in the batch case")
    args = p.parse_args()
    compare({"wire": wire}, args.repeat, args.number, args.batch)


if __name__ == "__main__":
    main()
