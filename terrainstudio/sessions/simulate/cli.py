"""``terrainstudio simulate``: make a simulated run (a session folder) of one of the procedural worlds."""

from __future__ import annotations

from pathlib import Path

import typer

__all__ = ["register"]


def register(app: typer.Typer) -> None:
    """Add the ``simulate`` command to the ``terrainstudio`` app."""

    @app.command("simulate")
    def simulate_cmd(
        world: str = typer.Option(..., "--world", help="indoor_obstacles | outdoor_flexible | terrain_patches | climbing_wall"),
        seed: int = typer.Option(0, "--seed", help="random seed: the same seed gives identical files"),
        duration: float = typer.Option(20.0, "--duration", help="run length in seconds"),
        out: Path = typer.Option(..., "--out", help="folder the session folder is created in"),
        name: str = typer.Option(None, "--name", help="session folder name (default <world>_s<seed>)"),
        rate: float = typer.Option(None, "--rate", help="frame rate in Hz (default: the world's, 10 Hz)"),
        keyframe_interval: float = typer.Option(1.0, "--keyframe-interval", help="seconds between keyframes"),
        robot: str = typer.Option(None, "--robot", help="robot model (default: the world's)"),
        features: bool = typer.Option(True, "--features/--no-features", help="store visual feature channels with the keyframes"),
        camera: bool = typer.Option(True, "--camera/--no-camera", help="render RGB-D images"),
        camera_rate: float = typer.Option(None, "--camera-rate", help="images per second (default: the world's, 1 Hz)"),
        image_size: str = typer.Option(None, "--image-size", help="WIDTHxHEIGHT of the images (default: the world's)"),
        lidar_beams: int = typer.Option(541, "--lidar-beams", help="beams per lidar line (541 = 0.5 deg over 270 deg)"),
        lidar_line_rate: float = typer.Option(40.0, "--lidar-line-rate", help="lidar lines per second"),
        truth_resolution: float = typer.Option(None, "--truth-resolution", help="cell size of the stored world truth (default 0.05 m)"),
        overwrite: bool = typer.Option(False, "--overwrite", help="replace an existing session of the same name"),
        aerial: float = typer.Option(0.0, "--aerial", help="also write an aerial coloured scan <out>/<name>_aerial.laz with this point spacing in m (doc 003; 0 = none)"),
    ) -> None:
        """Simulate a run in a procedural world and write it as a session folder (validated)."""
        from terrainstudio.sessions.simulate.run import SimConfig, simulate
        from terrainstudio.sessions.simulate.sensors import LidarConfig
        from terrainstudio.sessions.simulate.worlds import WORLD_NAMES

        if world not in WORLD_NAMES:
            typer.echo(f"error: --world: expected one of {', '.join(WORLD_NAMES)}, found {world!r}", err=True)
            raise typer.Exit(2)
        width = height = None
        if image_size:
            try:
                width, height = (int(v) for v in image_size.lower().split("x"))
                if width <= 0 or height <= 0:
                    raise ValueError
            except ValueError:
                typer.echo(f"error: --image-size: expected WIDTHxHEIGHT (e.g. 320x240), found {image_size!r}", err=True)
                raise typer.Exit(2)
        try:
            cfg = SimConfig(
                world=world, seed=seed, duration_s=duration, rate_hz=rate, keyframe_interval_s=keyframe_interval,
                name=name, robot=robot, features=features, camera=camera, camera_rate_hz=camera_rate,
                image_width=width, image_height=height, world_truth_resolution=truth_resolution,
                lidar=LidarConfig(beams=lidar_beams, line_rate_hz=lidar_line_rate),
            )
            res = simulate(cfg, out, overwrite=overwrite)
        except (ValueError, FileExistsError) as e:
            typer.echo(f"error: {e}", err=True)
            raise typer.Exit(2)
        total = sum(res.timings.values())
        typer.echo(f"wrote {res.path} ({len(res.true_pose)} frames, {len(res.keyframes)} keyframes) in {total:.1f} s")
        if aerial > 0:
            from terrainstudio.sessions.simulate.aerial import aerial_scan, aerial_scan_path, write_aerial_scan

            xyz, rgb, mat = aerial_scan(res.world, spacing=aerial, seed=seed)
            typer.echo(f"wrote {write_aerial_scan(aerial_scan_path(res.path), xyz, rgb, mat)} ({len(xyz)} points)")
