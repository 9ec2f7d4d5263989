"""Write the example log and truth file of the README's track figure (docs/track.png).

``python docs/make_track_example.py OUT_DIR`` simulates the paper's scenario 2 (seed 11, 600
samples), blanks the measurements of 40 rows (a sonar dropout, rows 150-189) and of 20 rows at
random, and writes ``OUT_DIR/log.csv`` (the input of ``jaxtma track``) and ``OUT_DIR/truth.csv``
(the true state per time, the ``--truth`` input of ``jaxtma plot``). Then::

    jaxtma track OUT_DIR/log.csv -o OUT_DIR/track.csv --plot OUT_DIR/track_notruth.png
    jaxtma plot OUT_DIR/track.csv --truth OUT_DIR/truth.csv -o docs/track.png
"""

from __future__ import annotations

import sys
from pathlib import Path

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

from jaxtma import io, scenario  # noqa: E402


def main(out_dir: str) -> None:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    truth, m = scenario.simulate(jax.random.PRNGKey(11), scenario.scenario2(), 600)
    z = np.array(m.z)
    rng = np.random.default_rng(3)
    z[150:190] = np.nan
    z[rng.choice(np.arange(10, 600), size=20, replace=False), rng.integers(0, 3, 20)] = np.nan
    io.write_log(out / "log.csv", m._replace(z=z))
    io.write_truth(out / "truth.csv", truth.time, truth.state)
    print(f"wrote {out / 'log.csv'} and {out / 'truth.csv'}")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "track_example")
