"""An append-only journal of answers that arrived but are not yet committed to the store.

Teacher answers cost money. The label stage appends each answer to the journal the moment
it arrives (one JSON line, flushed to the OS, so a SIGKILL loses nothing) and commits
answers to DuckDB in batches. The journal is a series of segment files: taking a batch
to commit closes the current segment, and the segment is deleted once its batch is
committed, so answers that arrive during a commit are never dropped with it. The next
run replays whatever segments a crash left behind before it asks anything; call ids make
the replay idempotent.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Sequence

from labels.teachers.base import LabelRequest, TeacherAnswer


class AnswerJournal:
    def __init__(self, path: str | Path) -> None:
        """``path`` names the journal, e.g. ``labels.journal.jsonl``; segments go beside it."""
        self.path = Path(path)
        self._segment = 0
        self._f = None

    def _segments(self) -> list[Path]:
        stem = self.path.name.removesuffix(".jsonl")
        return sorted(self.path.parent.glob(f"{stem}.*.jsonl"), key=lambda p: int(p.name.split(".")[-2]))

    def _segment_path(self, n: int) -> Path:
        return self.path.parent / f"{self.path.name.removesuffix('.jsonl')}.{n}.jsonl"

    def append(self, teacher: str, model: str, answers: Sequence[TeacherAnswer]) -> None:
        if self._f is None:
            existing = self._segments()
            self._segment = int(existing[-1].name.split(".")[-2]) + 1 if existing else 0
            self._f = open(self._segment_path(self._segment), "a", encoding="utf-8")
        lines = []
        for a in answers:
            d = dict(vars(a))  # shallow: dataclasses.asdict deep-copies and costs more than the request
            d["request"] = vars(a.request)
            lines.append(json.dumps({"teacher": teacher, "model": model, **d}))
        self._f.write("\n".join(lines) + "\n")
        self._f.flush()

    def rotate(self) -> Path | None:
        """Close the current segment (its answers are about to be committed) and return it."""
        if self._f is None:
            return None
        self._f.close()
        self._f = None
        return self._segment_path(self._segment)

    @staticmethod
    def _read(path: Path) -> list[tuple[str, str, TeacherAnswer]]:
        out = []
        for line in path.read_text(encoding="utf-8").splitlines():
            try:
                d = json.loads(line)
            except json.JSONDecodeError:
                continue  # a torn last line: the process died mid-write
            teacher, model = d.pop("teacher"), d.pop("model")
            d["request"] = LabelRequest(**d["request"])
            out.append((teacher, model, TeacherAnswer(**d)))
        return out

    def replay(self, store) -> int:
        """Commit what a crashed run left in the journal; return the number of answers."""
        segments = self._segments()
        entries = [entry for seg in segments for entry in self._read(seg)]
        groups: dict[tuple[str, str], list[TeacherAnswer]] = {}
        for teacher, model, answer in entries:
            groups.setdefault((teacher, model), []).append(answer)
        for (teacher, model), answers in groups.items():
            store.add_answers(teacher, model, answers)
        for seg in segments:
            seg.unlink()
        return len(entries)

    def close(self) -> None:
        self.rotate()
