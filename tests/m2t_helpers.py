"""A tiny random causal LM (Llama architecture) with a word-level tokenizer, saved as a Hugging Face
folder: the stand-in LLM of the captioner tests (nothing pretrained, offline, fast)."""

from __future__ import annotations

from pathlib import Path

import torch

WORDS = (
    "a the person man woman someone walks runs jumps kicks punches waves claps bows sits squats turns "
    "forward backward left right with their hand arm leg foot and then slowly quickly twice once in place"
).split()
SPECIAL = ["<pad>", "<unk>", "<s>", "</s>"]


def make_tiny_llm(folder: Path, hidden: int = 32, layers: int = 2, heads: int = 4, seed: int = 0) -> Path:
    """Write a random LlamaForCausalLM (q_proj / v_proj present, as LoRA needs) and its tokenizer."""
    from tokenizers import Tokenizer, models, pre_tokenizers
    from transformers import LlamaConfig, LlamaForCausalLM, PreTrainedTokenizerFast

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    vocab = {token: index for index, token in enumerate(SPECIAL + WORDS + [".", ","])}
    backend = Tokenizer(models.WordLevel(vocab=vocab, unk_token="<unk>"))
    backend.pre_tokenizer = pre_tokenizers.Sequence([pre_tokenizers.Whitespace()])
    tokenizer = PreTrainedTokenizerFast(
        tokenizer_object=backend, unk_token="<unk>", pad_token="<pad>", bos_token="<s>", eos_token="</s>"
    )
    tokenizer.save_pretrained(str(folder))
    config = LlamaConfig(
        vocab_size=len(vocab),
        hidden_size=hidden,
        intermediate_size=hidden * 2,
        num_hidden_layers=layers,
        num_attention_heads=heads,
        num_key_value_heads=heads,
        max_position_embeddings=128,
        pad_token_id=0,
        bos_token_id=2,
        eos_token_id=3,
        tie_word_embeddings=True,
        initializer_range=0.2,
    )
    torch.manual_seed(seed)
    LlamaForCausalLM(config).save_pretrained(str(folder))
    return folder
