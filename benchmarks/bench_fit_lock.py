"""What fitting onto the skeleton and locking the feet add to a generation, and what they do to walks.

    .venv/bin/python benchmarks/bench_fit_lock.py [--bundle models/default] [--threads 2] [--repeats 7]
        [--samples 16] [--walks 16]

Time: one 196-frame generation of the bundle (batch 1, its guidance and iterations: text -> codes
-> features -> joints, as the engine decodes it) side by side with each part of finishing that clip
(`backend.generation.finish_motion`): the fit onto the skeleton, the planted contacts and the lock,
the whole step with and without the lock, and the features of the final joints (computed only when
a sample's features are read); medians over interleaved repeats. Then the same for a pass of
--samples clips (what one request of the service's most samples costs).

Walks (--walks N; 0 skips): N clips of "a person walks forward", 6 s, seeds 0..N-1, as
Engine.generate makes them: planted-foot sliding (backend.motion.plausibility.planted_foot_sliding,
median over the walks) as decoded, fitted and locked; how the planted feet hold (on the frames the
lock planted: their mean horizontal speed before and after, the lock's max drift, the pelvis drop);
and how far the fit moved the wrists and the ankles and toes (median and 95th percentile over every
frame of every walk).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from benchmarks.timing import interleaved_medians  # noqa: E402

FRAMES = 196
PROMPT = "a person walks forward"


def timing(engine, repeats: int, samples: int) -> None:
    from backend.generation import decoded_contacts, features_of, finish_motion, generate_features, to_clips
    from backend.motion.foot_lock import foot_lock, planted_contacts
    from backend.motion.skeleton_fit import fit_to_skeleton

    models = engine._generation_models()
    guidance, iterations = engine._settings(None, None)
    fps = engine.bundle.fps

    def generate():
        generated = generate_features(models, [PROMPT], [FRAMES], [0], guidance=guidance, iterations=iterations)
        return to_clips(generated, engine._normalizer, engine.bundle.skeleton)[0]

    features, joints = generate()
    contacts = decoded_contacts(features)
    fitted = fit_to_skeleton(joints.astype(np.float64)).joints
    planted = planted_contacts(fitted, contacts, fps)
    locked = foot_lock(fitted, planted).joints
    parts = {
        "generation (text -> joints)": generate,
        "fit_to_skeleton": lambda: fit_to_skeleton(joints.astype(np.float64)),
        "planted_contacts + foot_lock": lambda: foot_lock(fitted, planted_contacts(fitted, contacts, fps)),
        "finish_motion (fit and lock)": lambda: finish_motion(joints, contacts, fps=fps),
        "finish_motion, foot_lock off": lambda: finish_motion(joints, contacts, foot_lock=False, fps=fps),
        "features_of the final joints *": lambda: features_of(locked),
    }
    times = dict(zip(parts, interleaved_medians(list(parts.values()), repeats)))
    base = times["generation (text -> joints)"]
    print(
        f"one {FRAMES}-frame clip, batch 1, guidance {guidance:g}, {iterations} iterations; "
        f"median of {repeats} interleaved runs:"
    )
    for name, seconds in times.items():
        print(f"  {name:32s} {seconds * 1000:9.1f} ms  ({seconds / base * 100:5.1f}% of the generation)")
    print("  * only when a sample's .features is read (ranking; Python callers), not for the service or the CLI")
    if samples > 1:
        texts, seeds = [PROMPT] * samples, list(range(samples))

        def generate_batch():
            generated = generate_features(
                models, texts, [FRAMES] * samples, seeds, guidance=guidance, iterations=iterations
            )
            return to_clips(generated, engine._normalizer, engine.bundle.skeleton)

        clips = generate_batch()
        batch, finish = interleaved_medians(
            [generate_batch, lambda: [finish_motion(j, decoded_contacts(f), fps=fps) for f, j in clips]], repeats
        )
        print(
            f"{samples} samples in one pass: generation {batch * 1000:.0f} ms, finish_motion of all "
            f"{finish * 1000:.0f} ms ({finish / batch * 100:.1f}%)"
        )


def walks(engine, count: int) -> None:
    from backend.generation import decoded_contacts, finish_motion, generate_features, to_clips
    from backend.motion.foot_lock import planted_contacts, planted_speed
    from backend.motion.plausibility import planted_foot_sliding
    from backend.motion.skeleton_fit import FEET, HANDS, fit_to_skeleton

    guidance, iterations = engine._settings(None, None)
    fps = engine.bundle.fps
    generated = generate_features(
        engine._generation_models(),
        [PROMPT] * count,
        [120] * count,
        list(range(count)),
        guidance=guidance,
        iterations=iterations,
    )
    rows, hands, feet, finished_joints = [], [], [], None
    for features, joints in to_clips(generated, engine._normalizer, engine.bundle.skeleton):
        contacts = decoded_contacts(features)
        fit = fit_to_skeleton(joints.astype(np.float64))
        hands.append(fit.displacement[:, list(HANDS)].ravel())
        feet.append(fit.displacement[:, list(FEET)].ravel())
        finished = finish_motion(joints, contacts, fps=fps)
        planted = planted_contacts(fit.joints, contacts, fps)
        mask = np.stack([planted[:, 0] > 0.5, planted[:, 2] > 0.5], axis=-1)
        rows.append(
            (
                planted_foot_sliding(joints),
                planted_foot_sliding(fit.joints),
                planted_foot_sliding(finished.joints),
                planted_speed(fit.joints, mask),
                planted_speed(finished.joints, mask),
                mask.mean(),
                finished.lock["max_drift"],
                finished.lock["max_pelvis_drop"],
                finished.lock["reverted_frames"],
            )
        )
        finished_joints = finished_joints if rows[1:] else finished.joints
    # the same walk as users get it (Engine.generate decodes the same codes and finishes them so)
    same = np.abs(engine.generate(PROMPT, seconds=6.0, seed=0)[0].samples[0].joints - finished_joints)
    r = np.array(rows, dtype=np.float64)
    hands, feet = np.concatenate(hands), np.concatenate(feet)
    print(
        f"\n{count} walks ('{PROMPT}', 6 s, seeds 0-{count - 1}); Engine.generate's seed 0 matches to "
        f"{same.max():.1e} m"
    )
    print(
        f"  planted-foot sliding (median over walks): decoded {np.nanmedian(r[:, 0]):.3f}, fitted "
        f"{np.nanmedian(r[:, 1]):.3f}, locked {np.nanmedian(r[:, 2]):.3f} m/s "
        f"(walks: max locked {np.nanmax(r[:, 2]):.3f})"
    )
    print(
        f"  the lock's planted frames ({r[:, 5].mean() * 100:.1f}% of foot-frames): mean speed "
        f"{np.nanmean(r[:, 3]):.3f} -> {np.nanmean(r[:, 4]):.3f} m/s; max drift {r[:, 6].max() * 100:.2f} cm; "
        f"pelvis drop median {np.median(r[:, 7]) * 100:.1f}, max {r[:, 7].max() * 100:.1f} cm; "
        f"reverted frames {int(r[:, 8].sum())}"
    )
    print(
        f"  the fit moved the wrists by median {np.median(hands) * 100:.2f} cm, p95 {np.percentile(hands, 95) * 100:.2f} cm; "
        f"the ankles and toes by median {np.median(feet) * 100:.2f} cm, p95 {np.percentile(feet, 95) * 100:.2f} cm"
    )


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bundle", default=str(Path(__file__).resolve().parents[1] / "models" / "default"))
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--samples", type=int, default=16, help="also time a pass of this many samples (1: skip)")
    parser.add_argument("--walks", type=int, default=16, help="walks to measure (0: timing only)")
    args = parser.parse_args()
    import torch

    from backend.service.engine import Engine

    torch.set_num_threads(args.threads)
    engine = Engine(args.bundle, device="cpu", batching=False)
    print(f"bundle {args.bundle} ({engine.bundle.hash[:12]}), CPU, {args.threads} threads")
    timing(engine, args.repeats, args.samples)
    if args.walks:
        walks(engine, args.walks)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
