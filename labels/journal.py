"""An append-only journal of answers that arrived but are not yet committed to the store.

Teacher answers cost money. The label stage appends each answer here the moment it
arrives (one JSON line, flushed to the OS, so a SIGKILL loses nothing), commits answers
to DuckDB in batches, and clears the journal after each commit. The next run replays
whatever a crash left behind before it asks anything; call ids make the replay idempotent.
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict
from pathlib import Path
from typing import Sequence

from labels.teacher import LabelRequest, TeacherAnswer


class AnswerJournal:
    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._f = None

    def append(self, teacher: str, model: str, answers: Sequence[TeacherAnswer]) -> None:
        if self._f is None:
            self._f = open(self.path, "a", encoding="utf-8")
        for a in answers:
            self._f.write(json.dumps({"teacher": teacher, "model": model, **asdict(a)}) + "\n")
        self._f.flush()

    def read(self) -> list[tuple[str, str, TeacherAnswer]]:
        """Every complete line; a torn last line (killed mid-write) is ignored."""
        if not self.path.exists():
            return []
        out = []
        for line in self.path.read_text(encoding="utf-8").splitlines():
            try:
                d = json.loads(line)
            except json.JSONDecodeError:
                continue
            teacher, model = d.pop("teacher"), d.pop("model")
            d["request"] = LabelRequest(**d["request"])
            out.append((teacher, model, TeacherAnswer(**d)))
        return out

    def replay(self, store) -> int:
        """Commit what a crashed run left in the journal; return the number of answers."""
        entries = self.read()
        groups: dict[tuple[str, str], list[TeacherAnswer]] = {}
        for teacher, model, answer in entries:
            groups.setdefault((teacher, model), []).append(answer)
        for (teacher, model), answers in groups.items():
            store.add_answers(teacher, model, answers)
        self.clear()
        return len(entries)

    def clear(self) -> None:
        if self._f is not None:
            self._f.truncate(0)
            self._f.seek(0)
        elif self.path.exists():
            os.truncate(self.path, 0)

    def close(self) -> None:
        if self._f is not None:
            self._f.close()
            self._f = None
        if self.path.exists() and self.path.stat().st_size == 0:
            self.path.unlink()
