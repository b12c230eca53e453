"""Bundled target descriptions (YAML, millimetres and degrees).

``rigcore.target.load_target("cubesat_2u")`` reads ``cubesat_2u.yaml`` from this folder;
:data:`PATH` is the folder itself.
"""

from pathlib import Path

PATH = Path(__file__).resolve().parent

