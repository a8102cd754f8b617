"""Pure-Python reference loop for `robofft bench libero`: the same LIBERO task, cameras and render settings as
the bridge, stepped from Python with the same kind of random actions; prints env steps/s as JSON.

usage: python bench_loop.py SUITE TASK STEPS FAST_RENDER(0|1) [PROCESSES]
With PROCESSES > 1 the envs run in spawn-started processes (one env each), like the bridge's workers.
"""

import json
import multiprocessing as mp
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))


def run(suite, task, steps, fast, out):
    import numpy as np

    import libero_worker as w

    w.reset(0, suite, task, 0, 10, 256, 7, fast)
    rng = np.random.default_rng(0)
    act = lambda: list(rng.uniform(-0.3, 0.3, 6)) + [-1.0]
    for _ in range(3):
        w.step(0, act())
    t0 = time.perf_counter()
    for _ in range(steps):
        w.step(0, act())
    out.put(steps / (time.perf_counter() - t0))


def main():
    suite, task, steps, fast = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4] == "1"
    procs = int(sys.argv[5]) if len(sys.argv) > 5 else 1
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    ps = [ctx.Process(target=run, args=(suite, task, steps, fast, q)) for _ in range(procs)]
    for p in ps:
        p.start()
    rates = [q.get() for _ in ps]
    for p in ps:
        p.join()
    print(json.dumps({"processes": procs, "steps_per_s": sum(rates)}))


if __name__ == "__main__":
    main()
