"""Label throughput of the http teacher against the ideal, measured in one run.

A local OpenAI-compatible server (tests/teacher_server.py, in its own process) answers
every request after a fixed latency. The label stage's real streaming path (journal on
arrival, DuckDB commits in batches) sends N requests at concurrency C; the ideal is
C / latency requests per second. Prints achieved / ideal (target >= 0.80 at C=16, 50 ms).
``--smoke`` runs it at tiny budgets (its ratios mean nothing; tests/test_benchmarks.py runs it
so the script cannot rot).
"""

from __future__ import annotations

import argparse
import asyncio
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from labels.teachers.base import LabelRequest  # noqa: E402
from labels.teachers.http import HttpTeacher, HttpTeacherConfig  # noqa: E402
from labels.teachers.journal import AnswerJournal  # noqa: E402
from pipeline.records import Store  # noqa: E402
from pipeline.stages.label import LabelConfig, _ask_streaming  # noqa: E402

CAPTION = ("You are in the middle lane of 3 lanes, driving at a fast speed. In your lane a car is dangerously "
           "close ahead. To your left the lane is free. To your right the lane is occupied.")


SMOKE = {"requests": 32, "latency": 0.01, "joint_states": 4}
"""``--smoke``: the budgets of a run that only checks the script works (overriding the flags)."""


def joint_saving(base_url: str, states: int = 50) -> None:
    """Calls and prompt tokens (as the server reports them) for per-task against joint labelling."""
    out = {}
    for joint in (False, True):
        t = HttpTeacher(HttpTeacherConfig(base_url=base_url, model="bench", concurrency=8, joint=joint))
        tasks = ["joint"] if joint else ["expert", "critic"]
        reqs = [LabelRequest(f"{i:032x}", CAPTION, task) for i in range(states) for task in tasks]
        answers = t.answer(reqs)
        calls = {a.call_id: a for a in answers}
        out[joint] = (len(calls), sum(a.prompt_tokens or 0 for a in calls.values()))
    (c0, t0), (c1, t1) = out[False], out[True]
    print(f"joint mode for {states} states: {c1} calls instead of {c0} ({c1 / c0:.2f}x), "
          f"{t1} prompt tokens instead of {t0} ({t1 / t0:.2f}x)")


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--requests", type=int, default=800)
    p.add_argument("--concurrency", type=int, default=16)
    p.add_argument("--latency", type=float, default=0.05)
    p.add_argument("--joint-states", type=int, default=50, help="states of the per-task against joint comparison")
    p.add_argument("--smoke", action="store_true", help=f"tiny budgets, overriding the flags above: {SMOKE}")
    args = p.parse_args(argv)
    if args.smoke:
        vars(args).update(SMOKE)
    server = subprocess.Popen([sys.executable, str(REPO / "tests" / "teacher_server.py"), "--latency", str(args.latency)],
                              stdout=subprocess.PIPE, text=True)
    try:
        base_url = server.stdout.readline().strip()
        teacher = HttpTeacher(HttpTeacherConfig(base_url=base_url, model="bench", concurrency=args.concurrency))
        requests = [LabelRequest(f"{i:032x}", CAPTION, "expert") for i in range(args.requests)]
        with tempfile.TemporaryDirectory() as tmp, Store(Path(tmp) / "labels.duckdb") as store:
            journal = AnswerJournal(Path(tmp) / "journal.jsonl")
            totals = {"calls": 0, "failed": 0, "labelled": 0, "prompt_tokens": 0, "completion_tokens": 0}
            warm = [LabelRequest(f"w{i}", CAPTION, "expert") for i in range(args.concurrency)]
            asyncio.run(_ask_streaming(store, journal, teacher, warm, LabelConfig(), dict(totals)))
            start = time.perf_counter()
            asyncio.run(_ask_streaming(store, journal, teacher, requests, LabelConfig(), totals))
            seconds = time.perf_counter() - start
            stored = store.load_expert("http:bench", "expert-1")
        achieved = args.requests / seconds
        ideal = args.concurrency / args.latency
        print(f"label throughput: {achieved:.1f} req/s at concurrency {args.concurrency}, {args.latency * 1000:.0f} ms "
              f"server latency; ideal {ideal:.0f} req/s; achieved / ideal = {achieved / ideal:.3f} (target >= 0.80); "
              f"{totals['failed']} failed, {len(stored) - args.concurrency} of {args.requests} stored")
        joint_saving(base_url, args.joint_states)
    finally:
        server.terminate()
        server.wait()


if __name__ == "__main__":
    main()
