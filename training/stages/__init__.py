"""One training loop per stage (vq, lamp, t2m, m2t), each on top of training.infra."""
