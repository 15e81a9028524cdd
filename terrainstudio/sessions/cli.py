"""``terrainstudio validate PATH [--json]`` and ``terrainstudio info PATH [--json]``.

PATH is one session folder or a data folder of sessions. ``validate`` prints every problem (file,
field, expected, found) and exits 1 when any session has an error; it never prints a traceback.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import typer

__all__ = ["register", "validate_paths"]


def validate_paths(path: Path, check_images: bool = True) -> dict:
    """``{"path", "valid", "sessions": [{"path", "valid", "errors", "warnings", "problems"}]}``."""
    from .validate import find_sessions, is_session_dir, validate_session

    path = Path(path)
    results = []
    if is_session_dir(path) or not path.is_dir():
        probs = validate_session(path, check_images=check_images)
        results.append((path, probs))
    else:
        valid, invalid = find_sessions(path, check_images=check_images)
        results += [(p, validate_session(p, check_images=check_images)) for p in valid]
        results += invalid
        results.sort(key=lambda r: str(r[0]))
    sessions = []
    for p, probs in results:
        errors = [q for q in probs if q.severity == "error"]
        sessions.append(
            {
                "path": str(p),
                "valid": not errors,
                "errors": len(errors),
                "warnings": len(probs) - len(errors),
                "problems": [q.to_dict() for q in probs],
            }
        )
    return {"path": str(path), "valid": bool(sessions) and all(s["valid"] for s in sessions), "sessions": sessions}


def register(app: typer.Typer) -> None:
    @app.command("validate")
    def validate_cmd(
        path: Path = typer.Argument(..., help="a session folder, or a data folder of sessions"),
        as_json: bool = typer.Option(False, "--json", help="print the report as JSON"),
        no_images: bool = typer.Option(False, "--no-images", help="skip the per-image header checks"),
    ) -> None:
        """Check sessions against format v1 (every file and field); exit code 1 on any error."""
        try:
            report = validate_paths(path, check_images=not no_images)
        except Exception as exc:  # noqa: BLE001 - never a traceback
            report = {"path": str(path), "valid": False, "sessions": [], "error": f"{type(exc).__name__}: {exc}"}
        if as_json:
            typer.echo(json.dumps(report, indent=1))
        else:
            if not report["sessions"]:
                typer.echo(f"{path}: no session found (a session folder holds manifest.json)" + (f" ({report['error']})" if report.get("error") else ""))
            for s in report["sessions"]:
                status = "OK  " if s["valid"] else "FAIL"
                extra = f", {s['warnings']} warning(s)" if s["warnings"] else ""
                typer.echo(f"{status} {s['path']}: {s['errors']} error(s){extra}")
                for q in s["problems"]:
                    typer.echo(f"  [{q['severity']}] {q['file']} :: {q['field']}")
                    typer.echo(f"      expected: {q['expected']}")
                    typer.echo(f"      found:    {q['found']}")
                    if q["message"] and not q["message"].startswith(q["file"] + ":"):
                        typer.echo(f"      ({q['message']})")
            n_bad = sum(not s["valid"] for s in report["sessions"])
            if len(report["sessions"]) > 1:
                typer.echo(f"{len(report['sessions'])} session(s), {n_bad} invalid")
        raise typer.Exit(0 if report["valid"] else 1)

    @app.command("info")
    def info_cmd(
        path: Path = typer.Argument(..., help="a session folder, or a data folder of sessions"),
        as_json: bool = typer.Option(False, "--json", help="print the summary as JSON"),
    ) -> None:
        """Summarise sessions: robot, frames, duration, keyframes, sensors, truth layers."""
        from .errors import SessionError
        from .reader import SessionReader
        from .validate import find_sessions, is_session_dir

        paths = [path] if is_session_dir(path) or not path.is_dir() else None
        invalid = []
        if paths is None:
            paths, invalid = find_sessions(path)
        out = []
        code = 0
        for p in paths:
            try:
                out.append(SessionReader(p).summary())
            except SessionError as exc:
                out.append({"path": str(p), "error": str(exc)})
                code = 1
            except Exception as exc:  # noqa: BLE001
                out.append({"path": str(p), "error": f"{type(exc).__name__}: {exc}"})
                code = 1
        for p, probs in invalid:
            out.append({"path": str(p), "error": f"invalid session ({sum(q.severity == 'error' for q in probs)} error(s)); run terrainstudio validate {p}"})
            code = 1
        if not out:
            out.append({"path": str(path), "error": "no session found"})
            code = 1
        if as_json:
            typer.echo(json.dumps(out if len(out) > 1 else out[0], indent=1))
        else:
            for s in out:
                if "error" in s:
                    typer.echo(f"{s['path']}: {s['error']}")
                    continue
                typer.echo(f"{s['name']}  ({s['path']})")
                if s["description"]:
                    typer.echo(f"  {s['description']}")
                typer.echo(f"  robot:      {s['robot']['name']} {s['robot']['params'] or ''}".rstrip())
                typer.echo(f"  frames:     {s['n_frames']} over {s['duration_s']:.1f} s ({s['rate_hz']} Hz), {s['distance_m']:.1f} m driven")
                typer.echo(f"  arrays:     {', '.join(s['frame_arrays'])}")
                g = s["keyframe_grid"]
                typer.echo(f"  keyframes:  {s['keyframes']}" + (f" of {g['shape'][0]} x {g['shape'][1]} cells at {g['resolution']} m" + (f", features {g['feature_names']}" if g.get("feature_names") else "") if g else ""))
                typer.echo(f"  lidar:      {s['lidar_scans']} scans, {s['lidar_points']} points")
                for c, ci in s["cameras"].items():
                    typer.echo(f"  camera:     {c}: {ci['images']} images {ci['size'][0]} x {ci['size'][1]}" + (" + depth" if ci["depth"] else ""))
                t = s["truth"]
                typer.echo(f"  truth:      {'yes: ' + ', '.join(t['files']) if t['present'] else 'none'}")
                for w in s["warnings"]:
                    typer.echo(f"  warning:    {w}")
        sys.stdout.flush()
        raise typer.Exit(code)
