"""Doc 002 attitude ahead in rerun: the series of ``workspace.attitude.attitude_series`` and the
mode advisor as a recording (``.rrd``).

Entities (timeline ``frame``): ``plots/attitude_ahead/{pitch,roll}/measured`` and
``.../predicted/<method>`` (degrees; a prediction made at frame i is logged at its arrival frame,
where the robot gets there), ``.../limit`` (the overturning limit), ``plots/attitude_ahead/danger``
(1 where the advising method's prediction passes a limit, at the frame it was made) and
``log/mode_advisor`` (a ``TextLog`` per advised frame: every mode's predicted pitch / roll, the
safest one marked).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["log_attitude_rerun"]


def log_attitude_rerun(series: dict, advice: list[dict], out_path, recording_id: str = "attitude") -> Path:
    """Write the recording; ``series`` from ``attitude_series``, ``advice`` from ``attitude_advice``."""
    import rerun as rr

    out = Path(out_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp")
    rec = rr.RecordingStream("terrainstudio_attitude", recording_id=recording_id)
    rec.save(str(tmp))
    n = len(series["t_s"])
    frames = np.arange(n)

    def send(path, f, v):
        v = np.asarray([np.nan if x is None else x for x in v], np.float64)
        ok = np.isfinite(v) & (np.asarray(f) >= 0)
        if ok.any():
            rec.send_columns(path, indexes=[rr.TimeColumn("frame", sequence=np.asarray(f)[ok])], columns=rr.Scalars.columns(scalars=v[ok]))

    arrival = np.asarray(series["arrival_frame"], np.int64)
    for q in ("pitch", "roll"):
        base = f"plots/attitude_ahead/{q}"
        send(f"{base}/measured", frames, series["measured"][q])
        for m in series["methods"]:
            send(f"{base}/predicted/{m}", arrival, series["predicted"][m][q])
        lim = series["limits_deg"][q]
        send(f"{base}/limit", frames, np.full(n, lim))
    danger = np.zeros(n)
    for a, b in series["danger"]:
        danger[a : b + 1] = 1.0
    send("plots/attitude_ahead/danger", frames, danger)
    for a in advice:
        rec.set_time("frame", sequence=int(a["frame"]))
        lines = [f"{m['mode']} {m['name']}: pitch {m['predicted'][a['method']]['pitch_deg']:.1f} roll "
                 f"{m['predicted'][a['method']]['roll_deg']:.1f} deg{' <- safest' if m['mode'] == a['safest'] else ''}"
                 for m in a["modes"]]
        rec.log("log/mode_advisor", rr.TextLog(f"{a['distance_cm']} cm ahead ({a['method']}): " + "; ".join(lines)))
    rec.flush()
    rec.disconnect()
    tmp.replace(out)
    return out
