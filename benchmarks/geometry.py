"""Measured geometry of the simulator: how exactly errors show in the images.

    python -m benchmarks.geometry

Disparity (right minus left, fine images) against commanded vergence error at 0.5, 2
and 5 m; image shift between consecutive frames against pan/tilt speed error; the
residual at zero error. Shifts measured by sub-pixel Lucas-Kanade (aec_dist/sim/measure.py).
"""

from __future__ import annotations

import numpy as np

from aec_dist.sim import BinocularHeadEnv
from aec_dist.sim.measure import gray, measure_shift
from benchmarks.common import write_result


def run(stimuli: int = 5) -> dict:
    env = BinocularHeadEnv()
    out: dict = {"vergence": {}, "pursuit": {}, "zero_error_rms_grey_levels": {}}
    for d in (0.5, 2.0, 5.0):
        errs = []
        for e in (-4, -2, -1, -0.5, -0.25, 0.25, 0.5, 1, 2, 4):
            for k in range(stimuli):
                env.reset(options={"stimulus": k, "distance": d, "vergence_error": e})
                fine = env.magno()[0]
                errs.append(measure_shift(fine[6:9], fine[9:12])[1] - env.errors()["vergence"])
        out["vergence"][str(d)] = {"max_abs_px": float(np.max(np.abs(errs))), "rms_px": float(np.sqrt(np.mean(np.square(errs))))}
    for joint, axis, sign in (("pan", 1, -1), ("tilt", 0, 1)):
        errs = []
        for e in (-4, -2, -1, -0.5, 0.5, 1, 2, 4):
            for k in range(stimuli):
                env.reset(options={"stimulus": k, f"{joint}_error": e})
                fine = env.magno()[0]
                errs.append(measure_shift(fine[0:3], fine[6:9])[axis] - sign * e)
        out["pursuit"][joint] = {"max_abs_px": float(np.max(np.abs(errs))), "rms_px": float(np.sqrt(np.mean(np.square(errs))))}
    rms = []
    for k in range(stimuli):
        env.reset(options={"stimulus": k, "distance": 2.0})
        fine = env.magno()[0]
        rms.append(float(np.sqrt(np.mean((gray(fine[6:9]) - gray(fine[9:12])) ** 2))))
    out["zero_error_rms_grey_levels"]["left_vs_right_2m"] = float(np.mean(rms))
    env.close()
    return out


def main() -> None:
    r = run()
    for d, v in r["vergence"].items():
        print(f"vergence at {d} m: disparity - error max {v['max_abs_px']:.3f} px, rms {v['rms_px']:.3f} px")
    for j, v in r["pursuit"].items():
        print(f"{j}: image shift - speed error max {v['max_abs_px']:.3f} px, rms {v['rms_px']:.3f} px")
    print(f"zero error, left vs right fine image at 2 m: {r['zero_error_rms_grey_levels']['left_vs_right_2m']:.2f} "
          "grey levels RMS")
    print("wrote", write_result("geometry", r))


if __name__ == "__main__":
    main()
