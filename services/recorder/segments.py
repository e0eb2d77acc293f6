"""A recording as a series of .rrd segments: ``PATH``, then ``<stem>.0001.rrd``, ``<stem>.0002.rrd``...

Each segment is a complete recording file (its own static model, styles, blueprint and footer),
all with the same application and recording id, so a viewer given several of them shows one
recording (``rerun runs/<id>/recording*.rrd``). :class:`services.recorder.policy.SegmentPolicy`
decides when to start the next one (simulated time or size) and how many of the oldest to delete
to keep the total under its cap; every rotation and deletion is logged.
"""
from __future__ import annotations

import logging
import uuid
from pathlib import Path

from services.recorder.policy import SegmentPolicy
from services.recorder.writer import open_recording, release_closed_streams

log = logging.getLogger("recorder")


def segment_path(path: Path, index: int) -> Path:
    """Segment ``index`` of the recording ``path`` (0 is ``path`` itself)."""
    return path if index == 0 else path.with_name(f"{path.stem}.{index:04d}{path.suffix}")


class SegmentedRecording:
    """The open segment's recording stream (:attr:`rec`) and the segments written so far."""

    def __init__(self, path: str | Path, policy: SegmentPolicy, *, application_id: str = "wbmpc",
                 recording_id: str | None = None, flush_s: float = 0.2):
        self.path = Path(path)
        self.policy = policy
        self.application_id = application_id
        self.recording_id = recording_id or uuid.uuid4().hex
        self.flush_s = flush_s
        self.index = 0
        self.files: list[Path] = [self.path]          #: segments on disk, oldest first
        self.rotations = 0
        self.deleted = 0
        self.bytes_deleted = 0
        self._t0_ns: int | None = None
        self.rec = self._open(self.path)

    def _open(self, path: Path):
        return open_recording(rrd=path, application_id=self.application_id,
                              recording_id=self.recording_id, flush_s=self.flush_s)

    @staticmethod
    def _size(p: Path) -> int:
        try:
            return p.stat().st_size
        except OSError:
            return 0

    def figures(self) -> dict:
        """Diag values: segments (on disk), rotations, segments_deleted, rrd_bytes (on disk),
        rrd_bytes_deleted."""
        return {"segments": len(self.files), "segment_index": self.index, "rotations": self.rotations,
                "segments_deleted": self.deleted, "rrd_bytes": sum(self._size(p) for p in self.files),
                "rrd_bytes_deleted": self.bytes_deleted}

    def due(self, t_ns: int) -> bool:
        """True if the open segment, now at simulated time ``t_ns``, should be closed."""
        if not t_ns:
            return False
        if self._t0_ns is None or t_ns < self._t0_ns:     # first data, or the clock restarted
            self._t0_ns = t_ns
        return self.policy.rotate(self._t0_ns, t_ns, self._size(self.files[-1]))

    def rotate(self, writer) -> None:
        """Close the open segment (its footer is written) and continue in the next one; then
        delete the oldest segments beyond the cap."""
        old_path = self.files[-1]
        self.index += 1
        new_path = segment_path(self.path, self.index)
        old = writer.attach(self._open(new_path))
        old.disconnect()
        self.rec = writer.rec
        del old                           # the last reference: Rerun may now free it
        release_closed_streams()
        self.files.append(new_path)
        self.rotations += 1
        span = (writer.latest_t_ns - (self._t0_ns or 0)) * 1e-9
        log.info("recording: closed segment %s (%.1f MB, %.0f s of stack time); writing %s",
                 old_path.name, self._size(old_path) / 1e6, span, new_path.name)
        self._t0_ns = writer.latest_t_ns
        n = self.policy.to_delete([self._size(p) for p in self.files])
        for p in self.files[:n]:
            size = self._size(p)
            try:
                p.unlink()
            except FileNotFoundError:
                pass
            self.deleted += 1
            self.bytes_deleted += size
            log.warning("recording: deleted the oldest segment %s (%.1f MB) to keep the total under "
                        "recorder.keep_mb = %.0f MB", p.name, size / 1e6, self.policy.keep_bytes / 1e6)
        del self.files[:n]
