"""What a small-preset M2T training step spends on LoRA dropout masks, side by side.

    .venv/bin/python benchmarks/bench_m2t_train_step.py [--bundle models/default] [--threads 2] [--repeats 5]

Three comparisons, each the median over repeats taken in turn, in one run:
  * the step's LoRA dropout calls (the input of every adapted projection, at the step's shape),
    forward and backward: torch's `F.dropout` (what peft's LoRA layers call) against
    `backend.models.dropout.dropout`;
  * the whole training step (forward, backward, AdamW) of the small preset's captioner on the
    packaged SmolLM2, with peft's `nn.Dropout` in the LoRA layers against `backend.models.dropout.Dropout`
    (what `Captioner` puts there);
  * the same step with the loss's vocabulary projection through the LLM's own forward (the logits
    of the last T + 1 positions, sliced: what LLMs that rescale their logits take) against the
    caption rows gathered first (what `Captioner.loss` does for a plain linear head).
The inputs are random query outputs and VQ tokens of the bundle's shapes and captions of the
corpus's typical length; the LoRA and projection weights are fresh (the time does not depend on them).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402
from timing import interleaved_medians  # noqa: E402  (benchmarks/, the script's folder)
from torch import nn  # noqa: E402

from backend.models.dropout import Dropout  # noqa: E402
from backend.models.dropout import dropout as cheap_dropout  # noqa: E402
from training.infra.device import autocast, uses_bf16  # noqa: E402

CAPTIONS = [
    "a person walks forward at a slow pace, then waves with the right hand.",
    "someone jumps in place three times.",
    "a man kicks forward with his left leg twice and then turns around to the right.",
    "the person claps their hands four times.",
    "a person first bows deeply, then squats down once and stands back up, and then kicks with the right foot twice.",
    "a woman runs in a counter-clockwise circle at a moderate pace.",
    "a person stretches both arms up above the head.",
    "a figure looks to the left and then to the right, then punches twice with the left hand.",
]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bundle", default="models/default")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    from backend.bundle import load_bundle
    from backend.models.m2t import CaptionerInputs, M2TConfig, build_captioner, lora_dropout_slots
    from training.stages.m2t import PRESETS

    bundle = load_bundle(args.bundle)
    preset = PRESETS["small"]
    stage = bundle.stages["m2t"].config
    config = M2TConfig.from_dict({**preset.model.to_dict(), **{k: v for k, v in stage.items() if k != "llm"}})
    torch.manual_seed(0)
    captioner = build_captioner(config).train()
    batch = preset.train.batch_size
    captions = (CAPTIONS * (batch // len(CAPTIONS) + 1))[:batch]
    lengths = torch.randint(10, config.max_motion_tokens + 1, (batch,))
    tokens = torch.randn(batch, config.max_motion_tokens, config.motion_dim)
    tokens = tokens * (torch.arange(config.max_motion_tokens)[None, :, None] < lengths[:, None, None])
    inputs = CaptionerInputs(torch.randn(batch, config.num_queries, config.query_dim), tokens, lengths)
    slots = lora_dropout_slots(captioner.llm)
    sequence = config.num_queries + config.motion_prefix_tokens + captioner.tokenize_targets(captions)[0].shape[1]
    width = captioner.llm.get_input_embeddings().embedding_dim
    print(
        f"small preset: batch {batch}, sequence {sequence} ({config.num_queries} queries + "
        f"{config.motion_prefix_tokens} VQ windows + caption), {len(slots)} LoRA layers; {args.threads} threads"
    )

    inputs_of_calls = [torch.randn(batch, sequence, width, requires_grad=True) for _ in slots]

    def dropout_pass(function):
        def run():
            sum(function(x, config.lora_dropout).sum() for x in inputs_of_calls).backward()

        return run

    torch_s, ours_s = interleaved_medians(
        [dropout_pass(lambda x, p: F.dropout(x, p, True)), dropout_pass(cheap_dropout)], args.repeats
    )
    print(
        f"LoRA dropout of one step ({len(slots)} calls, fwd + bwd): torch {torch_s * 1e3:.1f} ms, "
        f"backend.models.dropout {ours_s * 1e3:.1f} ms, ratio {torch_s / ours_s:.2f}x"
    )

    optimizer = torch.optim.AdamW([p for p in captioner.parameters() if p.requires_grad], lr=1e-4)
    device = torch.device("cpu")

    def step_with(mask_factory):
        def run():
            for masks, adapter in slots:
                if not isinstance(masks[adapter], mask_factory):
                    masks[adapter] = mask_factory(config.lora_dropout)
            optimizer.zero_grad(set_to_none=True)
            with autocast(device, preset.train.precision):  # as the trainer runs the forward pass
                loss, _ = captioner(inputs, captions)
            loss.backward()
            optimizer.step()

        return run

    peft_s, cheap_s = interleaved_medians([step_with(nn.Dropout), step_with(Dropout)], args.repeats)
    precision = "bf16" if uses_bf16(device, preset.train.precision) else "fp32"
    print(
        f"training step ({precision}): {peft_s * 1e3:.0f} ms with torch's dropout, {cheap_s * 1e3:.0f} ms with "
        f"backend.models.dropout, ratio {peft_s / cheap_s:.3f}x"
    )

    def step_with_head(gathered: bool):
        run = step_with(Dropout)

        def timed():
            captioner._head_is_linear = gathered
            run()

        return timed

    sliced_s, gathered_s = interleaved_medians([step_with_head(False), step_with_head(True)], args.repeats)
    captioner._head_is_linear = True
    print(
        f"training step ({precision}): {sliced_s * 1e3:.0f} ms with the logits of the last T + 1 positions, "
        f"{gathered_s * 1e3:.0f} ms with the caption rows gathered, ratio {sliced_s / gathered_s:.3f}x"
    )


if __name__ == "__main__":
    main()
