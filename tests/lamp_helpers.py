"""Tiny stand-ins for the LaMP tests: a random BERT folder with a small word-piece vocabulary and a
small random VQ-VAE. Nothing here is pretrained, so tests stay fast and offline."""

from __future__ import annotations

from pathlib import Path

import torch

SPECIAL_TOKENS = ["[PAD]", "[UNK]", "[CLS]", "[SEP]", "[MASK]"]
WORDS = (
    "a the person man woman walks runs jumps forward backward left right turns around slowly quickly "
    "and then waves hand arms sits down stands up kicks leg spins circle crouches steps side throws ball"
).split()


def make_tiny_bert(folder: Path, layers: int = 4, hidden: int = 32, heads: int = 4, seed: int = 0) -> Path:
    """Write a random BertModel + BertTokenizer (about 70 tokens) to `folder`; returns it."""
    from transformers import BertConfig, BertModel, BertTokenizerFast

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    letters = [chr(c) for c in range(ord("a"), ord("z") + 1)]
    vocab = SPECIAL_TOKENS + WORDS + letters + ["##" + c for c in letters] + [".", ","]
    vocab = {token: index for index, token in enumerate(dict.fromkeys(vocab))}
    tokenizer = BertTokenizerFast(vocab=vocab, do_lower_case=True)
    tokenizer.save_pretrained(str(folder))
    config = BertConfig(
        vocab_size=len(tokenizer),
        hidden_size=hidden,
        num_hidden_layers=layers,
        num_attention_heads=heads,
        intermediate_size=hidden * 2,
        max_position_embeddings=64,
        pad_token_id=tokenizer.pad_token_id,
    )
    torch.manual_seed(seed)
    BertModel(config, add_pooling_layer=False).save_pretrained(str(folder))
    return folder


def make_tiny_vqvae(code_dim: int = 16, num_codes: int = 32, seed: int = 0):
    """A random VQ-VAE (263-dim t2m features) whose codebook is initialised from data."""
    from backend.models.vqvae import VQVAE, VQVAEConfig

    torch.manual_seed(seed)
    vq = VQVAE(VQVAEConfig(num_codes=num_codes, code_dim=code_dim, width=32, depth=1))
    vq.train()
    with torch.no_grad():
        vq(torch.randn(4, 32, 263))  # initialises the codebook from encoder outputs
    return vq.eval()
