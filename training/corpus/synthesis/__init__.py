"""Procedural motion synthesis for the embedded corpus (the API is training.corpus.actions).

kinematics   pose tracks -> t2m joints: segment rotations on a neutral posture, two-bone IK
base         performer traits, the standing state between actions, curve helpers
gait         walk / jog / run (all directions, circles) and turning in place, by footsteps
gestures     actions on planted feet: stand, wave, raise arms, clap, punch, stretch, bow, look around
whole_body   jump, squat / crouch, sit on the floor, kick
engine       composing actions, blended transitions, leg-reach fitting, clip length limits
kit          mapping onto KIT-ML's 21-joint skeleton
"""

from training.corpus.synthesis.composer import GENERATORS, sole_offsets, synthesize

__all__ = ["GENERATORS", "sole_offsets", "synthesize"]
