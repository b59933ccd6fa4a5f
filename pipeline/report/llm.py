"""The report's section on an LLM teacher: what its labels agree on with the rules, and what they cost.

An experiment whose cells train on an ``http:`` teacher's labels, or whose references follow
one (``teacher:http:...``), gets this section; ``make readme`` copies it into the README
under its own heading (LLM_HEADING). Both tables come from the store by the SQL printed with
them, so ``llmppo sql`` gives the same numbers.
"""

from __future__ import annotations

from labels.teachers.rules import RULES_VERSION, RulesTeacher
from labels.vocab import ACTION_NAMES
from pipeline.records import Store
from pipeline.records.results import http_teachers
from pipeline.report.queries import fetch_rows, teacher_agreement_sql, teacher_throughput_sql

LLM_HEADING = "## A real LLM, on a CPU"


def collect_llm(store: Store, cells: list[dict]) -> list[dict]:
    """Per LLM teacher and expert prompt version: agreement with the rules per caption slot; its calls per task."""
    out = []
    for teacher in http_teachers(cells):
        out.append({"teacher": teacher, "throughput_sql": teacher_throughput_sql(teacher), "agreement": []})
        out[-1]["throughput"] = fetch_rows(store, out[-1]["throughput_sql"])
        for pv in store.prompt_versions("expert", teacher):
            sql = teacher_agreement_sql(teacher, pv, RulesTeacher.name, RULES_VERSION)
            out[-1]["agreement"].append({"prompt_version": pv, "sql": sql, "rows": fetch_rows(store, sql)})
    return out


def _name(action) -> str:
    return ACTION_NAMES[int(action)] if action is not None else "—"


def llm_lines(llm: list[dict], sql: bool = True) -> list[str]:
    """The section's markdown ([] when the experiment has no LLM teacher); the README's copy leaves the SQL out."""
    if not llm:
        return []
    lines = [LLM_HEADING, ""]
    for t in llm:
        for a in t["agreement"]:
            lines += [f"### `{t['teacher']}` ({a['prompt_version']}): its expert actions against the rules "
                      "teacher's, per caption slot", "",
                      "States both teachers labelled; *agreement*: the share where both chose the same action; the "
                      "usual action: the one each chose most often in that slot.", "",
                      "| slot | value | states | agreement % | its usual action | the rules' usual action |",
                      "|---|---|---|---|---|---|"]
            lines += [f"| {r['slot']} | {r['value']} | {r['states']} | {r['agreement']:.1f} | "
                      f"{_name(r['usual_action'])} | {_name(r['usual_reference_action'])} |" for r in a["rows"]]
            if not a["rows"]:
                lines.append("| — | no state has both teachers' labels here: run `llmppo label` (the rules) first | | | | |")
            lines += [""] + (["```sql", a["sql"], "```", ""] if sql else [])
        lines += [f"### `{t['teacher']}`: its labelling calls", "",
                  "Rates divide by the summed latency of the calls (one request at a time).", "",
                  "| prompt version | task | calls | ok | failed because | prompt tokens | completion tokens | median ms "
                  "| calls/s | completion tokens/s | tokens/s |", "|---|---|---|---|---|---|---|---|---|---|---|"]
        for r in t["throughput"]:
            lines.append(f"| {r['prompt_version']} | {r['task']} | {r['calls']} | {r['ok']} | {r['failed_because'] or '—'} | "
                         f"{r['prompt_tokens']} | {r['completion_tokens']} | {r['median_ms'] or 0:.0f} | "
                         f"{r['calls_per_s'] or 0:.2f} | {r['completion_tokens_per_s'] or 0:.1f} | "
                         f"{r['tokens_per_s'] or 0:.1f} |")
        lines += [""] + (["```sql", t["throughput_sql"], "```", ""] if sql else [])
    return lines
