"""``labrig import DATASET --out SESSION``: an external data set as a session."""

from __future__ import annotations

from pathlib import Path

import click

from labrig.cli._common import refuse_busy_folder


@click.command("import", short_help="Convert a data set into a session.")
@click.argument("dataset", type=click.Path(file_okay=False, exists=True, path_type=Path))
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), required=True,
              help="The new session folder.")
@click.option("--target", default="cubesat_2u", show_default=True,
              help="Target model the poses refer to (a bundled name, or a YAML/mesh file).")
@click.option("--range-prior-mm", type=click.FloatRange(min=0, min_open=True), default=None,
              help="Coarse camera-to-target range for the initializers, as measured on the "
                   "rig (a hint within +-25 %; default: none, the initializers estimate it "
                   "from the images).")
@click.option("--image-format", type=click.Choice(["png", "tiff"]), default="png",
              show_default=True, help="Lossless format of the stored images.")
def import_(dataset: Path, out: Path, target: str, range_prior_mm: float | None,
            image_format: str) -> None:
    """Convert the data set DATASET into a session, to evaluate the initializers on it.

    \b
    DATASET/
      camera.yaml  fx, fy, cx, cy, width, height [, k1, k2, p1, p2, k3]
      poses.csv    image,x_m,y_m,z_m,qx,qy,qz,qw[,angle_deg]
                   (T_cam_model per image: metres, quaternion x, y, z, w;
                    seven empty cells: no ground truth)
      images/...   the images named in poses.csv

    The ground truth is stored so that 'labrig process' and 'labrig report' evaluate the
    session without a calibration file (the calibration is recorded: identity).
    """
    # imported when run: `labrig --help` imports every command module (see labrig/cli/__init__.py)
    from labrig.importer import import_dataset

    refuse_busy_folder(out)

    s = import_dataset(dataset, out, target=target, range_prior_mm=range_prior_mm,
                       image_format=image_format)
    prior = "none" if s.range_prior_mm is None else f"{s.range_prior_mm:g} mm"
    click.echo(f"imported {s.frames} images ({s.with_truth} with ground truth) into {s.session}; "
               f"range prior {prior}")
    click.echo(f"next: labrig process {s.session} --method all && labrig report {s.session}")
