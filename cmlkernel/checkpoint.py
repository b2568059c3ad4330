"""Checkpoints of long runs: save the loop's state every N steps, resume from the last one.

A run loop hands :meth:`Checkpointer.save` everything it would need to go on (the filter,
its accumulators, the results so far) together with how many input events it has
consumed. :meth:`Checkpointer.restore` gives them back; the loop then skips that many
events of a fresh, deterministic event stream and continues, so the resumed run computes
exactly what the uninterrupted run would have (the same floating-point operations in the
same order): estimates, maps and figures are identical; only timings differ.

A checkpoint is one file, written atomically (a kill while writing leaves the previous
checkpoint), holding a format version, a fingerprint of the run (the command's inputs and
resolved configuration: a checkpoint of another run is refused) and the pickled state.
It is the run's own data, read back only from the run's output folder; like any pickle it
must not come from an untrusted source.
"""

from __future__ import annotations

import hashlib
import json
import pickle
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cmlkernel.errors import ConfigError, DataFormatError
from cmlkernel.outputs import atomic_write

#: bumped when the saved layout changes; an older checkpoint is refused, not misread
FORMAT_VERSION = 1
#: file name of a run's checkpoint in its output folder
CHECKPOINT_NAME = "checkpoint.pkl"


def fingerprint(identity: Any) -> str:
    """SHA-256 of ``identity`` (plain data: the inputs and configuration of a run)."""
    text = json.dumps(identity, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()


@dataclass
class Resumed:
    """What a checkpoint gives back: ``events`` consumed and the loop's ``state``."""

    events: int
    steps: int
    state: Any


class Checkpointer:
    """Saves a loop's state to ``path`` every ``every`` steps (0: never) and restores it.

    Args:
        path: the checkpoint file.
        every: steps between checkpoints (``>= 0``).
        identity: plain data naming the run (inputs, configuration); a checkpoint made
            with another identity is refused on restore.
        resume: restore from ``path`` (it must exist).
    """

    def __init__(self, path: str | Path, every: int, identity: Any, resume: bool = False):
        if every < 0:
            raise ConfigError(f"must be >= 0, got {every}", "--checkpoint-every")
        self.path = Path(path)
        self.every = int(every)
        self.fingerprint = fingerprint(identity)
        self.resume = resume
        self.saved = 0
        #: the filter steps the restored checkpoint had done (0: not resumed)
        self.resumed_steps = 0
        self._last_steps = 0

    def due(self, steps: int) -> bool:
        """True when ``steps`` filter steps call for a new checkpoint."""
        return self.every > 0 and steps - self._last_steps >= self.every

    def save(self, events: int, steps: int, state: Any) -> None:
        """Write a checkpoint after ``events`` input events and ``steps`` filter steps."""
        blob = pickle.dumps({"version": FORMAT_VERSION, "fingerprint": self.fingerprint,
                             "events": int(events), "steps": int(steps), "state": state},
                            protocol=pickle.HIGHEST_PROTOCOL)
        atomic_write(self.path, blob)
        self._last_steps = steps
        self.saved += 1

    def restore(self) -> Resumed | None:
        """The saved state when resuming, else ``None``.

        Raises:
            ConfigError: resuming without a checkpoint, or from another run's.
            DataFormatError: the file is not a checkpoint of this version.
        """
        if not self.resume:
            return None
        if not self.path.is_file():
            raise ConfigError(f"no checkpoint to resume from ({self.path} does not exist)",
                              "--resume")
        try:
            data = pickle.loads(self.path.read_bytes())  # noqa: S301 - the run's own file
        except Exception as e:  # noqa: BLE001 - any unpickling failure: not a checkpoint
            raise DataFormatError(f"not a readable checkpoint ({type(e).__name__})",
                                  str(self.path)) from None
        if not isinstance(data, dict) or data.get("version") != FORMAT_VERSION:
            raise DataFormatError(f"not a checkpoint of format {FORMAT_VERSION}",
                                  str(self.path))
        if data.get("fingerprint") != self.fingerprint:
            raise ConfigError(f"{self.path} was made by a run with other inputs or "
                              "configuration; rerun without --resume", "--resume")
        self._last_steps = self.resumed_steps = int(data["steps"])
        return Resumed(int(data["events"]), int(data["steps"]), data["state"])

    def remove(self) -> None:
        """Delete the checkpoint (the run it belongs to has completed)."""
        self.path.unlink(missing_ok=True)
