"""A whole processed session into one pandas DataFrame, with the errors of every frame.

    python docs/examples/session_errors.py SESSION [--calibration calibration.yaml] [--csv errors.csv]

Needs results (``labrig process SESSION``) and a calibration: given here, or recorded in
the session by ``labrig process --calibration``. Prints the success rate and mean errors of
the successes per method (as Table I of the reference paper) and the worst stage angles.
"""

from __future__ import annotations

import argparse

import labrig


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("session")
    ap.add_argument("--calibration", default=None, help="calibration.yaml (default: recorded)")
    ap.add_argument("--csv", default=None, help="also write the table as CSV")
    a = ap.parse_args()

    df = labrig.errors_table(a.session, calibration=a.calibration)
    print(f"{len(df)} rows, columns: {', '.join(df.columns)}")
    judged = df[df["truth_valid"]]
    for method, g in judged.groupby("method"):
        ok = g[g["success"]]
        print(f"{method}: success {g['success'].mean():.1%} of {len(g)} frames, "
              f"mean E_T {ok['position_error_m'].mean() * 100:.2f} cm, "
              f"mean E_R {ok['rotation_error_deg'].mean():.2f} deg")
        worst = g.sort_values("position_error_m", ascending=False).head(3)
        print("  largest position errors at stage angles (deg): "
              + ", ".join(f"{x:.1f}" for x in worst["angle_deg"]))
    if a.csv:
        df.to_csv(a.csv, index=False)
        print(f"wrote {a.csv}")


if __name__ == "__main__":
    main()
