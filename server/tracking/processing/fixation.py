"""Fixation: a point whose detector drops out holds its last value instead of jumping or vanishing.

Works on a bank of rows (one per protocol point), vectorised with numpy.  Per frame, an
observation is a *dropout* when it is absent, not finite, not valid, below the confidence
floor, or an implausible jump: its distance from where its last accepted observation would be
had it moved with the head exceeds ``jump_max`` face widths per elapsed frame.  The head's
motion is given per frame by the caller (a similarity fitted to the points themselves, see
:mod:`.motion`); without one, the face box's motion (centre shift and scale) stands in.  ``jump_confirm`` consecutive jumped observations that agree with each other are
accepted as a real relocation (the caller then restarts that row's filter).  A glitch small
enough to pass (under ``jump_max``) is then followed by a "jump" back: an observation that
fails against the last accepted one but agrees with the one before it (moved with the head)
is that *return*, accepted at once, and the row's filter restarts so the glitch leaves no tail.

A dropped-out point is *held*: its last output position is moved with the head every frame
(the same motion), so a held point follows the head rather than freezing in the image; with
no motion and no face box it is held in image pixels.  Its confidence decays linearly from
``held_conf * last_conf`` to 0 at the hold limit (``hold_frames`` frames or ``hold_seconds``,
whichever comes first; ``row_hold_seconds`` shortens it per row); past the limit it is
dropped (*expired*).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from server.tracking.processing.motion import IDENTITY, box_motion


@dataclass
class FixationCounts:
    """What fixation did, cumulatively (reported in the tracker's summary)."""

    dropouts: int = 0  # point-frames with no usable observation while the point was known
    low_conf: int = 0  # observations rejected for conf below the floor
    jumps: int = 0  # observations rejected as implausible jumps
    relocations: int = 0  # jumps accepted after confirmation
    returns: int = 0  # jumps back to the value before an accepted glitch (accepted, filter restarted)
    held: int = 0  # point-frames output as held
    expired: int = 0  # points dropped after the hold limit

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


@dataclass
class FixationStep:
    """The outcome of one frame: which rows to feed to the filter, which are held, which expired."""

    accept: np.ndarray  # bool (n,): observation accepted (feed the filter)
    relocate: np.ndarray  # bool (n,): accepted after a confirmed jump (restart the filter)
    held: np.ndarray  # bool (n,): output the held position
    expired: np.ndarray  # bool (n,): dropped this frame (forget the filter)
    held_xy: np.ndarray  # (n, 2) held positions (NaN where not held)
    held_conf: np.ndarray  # (n,) confidence of held points (0 where not held)


class Fixation:
    """Dropout hold, expiry and jump rejection for ``n`` points."""

    def __init__(self, n: int, *, hold_frames: int = 8, hold_seconds: float = 0.5, conf_floor: float = 0.2,
                 jump_max: float | np.ndarray = 0.2, jump_confirm: int = 2, held_conf: float = 0.5,
                 row_hold_seconds: np.ndarray | None = None) -> None:
        self.n = n
        self.hold_frames = hold_frames
        self.hold_seconds = hold_seconds
        #: (n,) per-row hold limit in seconds overriding ``hold_seconds`` (NaN = use it), e.g. the
        #: mouth, whose shape changes within a few frames, so a stale shape is soon wrong
        self.row_hold_seconds = row_hold_seconds
        self.conf_floor = conf_floor
        #: face widths per elapsed frame; a float, or (n,) per row (the mouth corners' own)
        self.jump_max = jump_max
        self.jump_confirm = jump_confirm
        self.held_conf = held_conf
        self.counts = FixationCounts()
        self.reset()

    def reset(self) -> None:
        n = self.n
        self.known = np.zeros(n, dtype=bool)
        # last accepted observation / the accepted one before it / last output position / last
        # rejected jump, each moved with the head since: one array, so one transform moves all
        self._moving = np.full((4, n, 2), np.nan)
        self.pred, self.pred_before, self.hold_abs, self.pending = self._moving
        self.last_box: tuple[float, float, float, float] | None = None  # last frame's (cx, cy, w, w)
        self.age = np.zeros(n, dtype=np.int64)
        self.t_last = np.zeros(n)
        self.last_conf = np.zeros(n)
        self.pending_count = np.zeros(n, dtype=np.int64)

    def step(self, t: float, xy: np.ndarray, valid: np.ndarray, conf: np.ndarray,
             face_c: tuple[float, float] | None, scale: float,
             motion: np.ndarray | None = None) -> FixationStep:
        """Classify this frame's observations.

        ``xy`` (n, 2) pixels (NaN = absent), ``valid`` (n,) the detector's flag, ``conf`` (n,)
        the detector's confidence, ``face_c`` the face box centre (None = no box), ``scale`` the
        face width in pixels, ``motion`` the head's 2x3 similarity since the last call (None:
        the face box's motion, identity without a box).
        """
        # Vectorised over every row (n is a face's points: a numpy call on all rows costs what
        # one on a selection does, the selection costs extra); masks pick the rows that count.
        if motion is None:
            s = float(scale)
            box = None if face_c is None else (float(face_c[0]) - s / 2, float(face_c[1]) - s / 2, s, s)
            if box is None or self.last_box is None:
                motion = IDENTITY
            else:
                motion = box_motion(self.last_box, box)
            if box is not None:
                self.last_box = box
        known = self.known
        n = self.n
        if np.count_nonzero(known):
            # unknown rows are NaN in all four and stay so; a pending value is only read while
            # its count is positive, and it was moved every frame since it was set
            flat = self._moving.reshape(-1, 2)  # (a view)
            np.add(flat @ motion[:, :2].T, motion[:, 2], out=flat)
        fin = np.isfinite(xy)
        present = fin[:, 0] & fin[:, 1] & valid
        low = present & (conf < self.conf_floor)
        if np.count_nonzero(low):
            self.counts.low_conf += int(np.count_nonzero(low))
            ok = present & ~low
        else:
            ok = present

        accept = ok & ~known
        relocate = np.zeros(n, dtype=bool)
        check = ok & known
        if np.count_nonzero(check):
            allowed = self.jump_max * scale * (self.age + 1)
            residual = xy - self.pred  # where the last observation would be had it moved with the head
            jump = check & (np.hypot(residual[:, 0], residual[:, 1]) > allowed)
            accept |= check & ~jump
            if np.count_nonzero(jump):
                # the return after a glitch that was accepted (it stayed under jump_max): the new
                # value agrees with the state before the glitch, so it is the point, not a jump
                back = xy - self.pred_before
                ret = jump & (np.hypot(back[:, 0], back[:, 1]) <= allowed)
                if np.count_nonzero(ret):
                    self.counts.returns += np.count_nonzero(ret)
                    relocate |= ret
                    accept |= ret
                    jump &= ~ret
            if np.count_nonzero(jump):
                self.counts.jumps += np.count_nonzero(jump)
                pres = xy - self.pending
                agree = jump & (self.pending_count > 0) & (np.hypot(pres[:, 0], pres[:, 1]) <= self.jump_max * scale)
                new = jump & ~agree
                self.pending_count[agree] += 1
                self.pending_count[new] = 1
                self.pending[jump] = xy[jump]
                confirmed = jump & (self.pending_count >= self.jump_confirm)
                relocate |= confirmed
                accept |= confirmed
                self.counts.relocations += np.count_nonzero(confirmed)

        # accepted rows
        acc2 = accept[:, None]
        first = accept & ~known
        if np.count_nonzero(first) or np.count_nonzero(relocate):
            np.copyto(self.pred_before, np.where((first | relocate)[:, None], xy, self.pred), where=acc2)
        else:
            np.copyto(self.pred_before, self.pred, where=acc2)
        np.copyto(self.pred, xy, where=acc2)
        known |= accept
        np.copyto(self.age, 0, where=accept)
        np.copyto(self.t_last, t, where=accept)
        np.copyto(self.last_conf, np.minimum(np.maximum(conf, 0.0), 1.0), where=accept)  # (clip to 0..1)
        np.copyto(self.pending_count, 0, where=accept)

        # dropouts of known rows
        drop = known & ~accept
        held_xy = np.full((n, 2), np.nan)
        if not np.count_nonzero(drop):
            return FixationStep(accept, relocate, drop, drop.copy(), held_xy, np.zeros(n))
        self.counts.dropouts += int(np.count_nonzero(drop))
        self.age += drop
        frac_f = self.age / (self.hold_frames + 1.0)
        hold_s = np.full(n, float(self.hold_seconds))
        if self.row_hold_seconds is not None:
            rows = np.asarray(self.row_hold_seconds, dtype=np.float64)
            hold_s = np.where(np.isnan(rows), hold_s, np.minimum(rows, hold_s))
        with np.errstate(divide="ignore", invalid="ignore"):
            frac_t = np.where(hold_s > 0, (t - self.t_last) / np.where(hold_s > 0, hold_s, 1.0), np.inf)
        frac = np.maximum(frac_f, frac_t)
        expired = drop & ((self.age > self.hold_frames) | (frac >= 1.0))
        held = drop & ~expired
        self.counts.expired += np.count_nonzero(expired)
        self.counts.held += np.count_nonzero(held)
        if np.count_nonzero(expired):
            known[expired] = False
            self.pending_count[expired] = 0
            self.hold_abs[expired] = np.nan
            self.pred[expired] = np.nan
            self.pred_before[expired] = np.nan
            self.pending[expired] = np.nan  # (unread once the count is 0; NaN keeps unknown rows NaN)

        if np.count_nonzero(held):
            held_xy[held] = self.hold_abs[held]
        held_conf = np.where(held, self.held_conf * self.last_conf * np.clip(1.0 - frac, 0.0, 1.0), 0.0)
        return FixationStep(accept, relocate, held, expired, held_xy, held_conf)

    def store(self, rows: np.ndarray, out_xy: np.ndarray, face_c: tuple[float, float] | None = None,
              scale: float = 0.0) -> None:
        """Remember the output positions of the accepted ``rows`` (bool mask) as their hold values.

        (``face_c`` and ``scale`` are accepted for compatibility; the hold moves with the head
        motion given to :meth:`step`.)
        """
        np.copyto(self.hold_abs, out_xy, where=np.asarray(rows, dtype=bool)[:, None])
