"""Instruction parser on Qwen3-VL (``Qwen3VLForConditionalGeneration`` + tokenizer, from a local directory).

A fixed prompt asks for the instruction's target objects as an ordered JSON list of short noun phrases;
decoding is greedy (deterministic). The answer must contain a JSON list of 1..8 non-empty strings,
otherwise ``ParserAnswerError`` says which instruction and what came back. The embedded (no-weights)
parser lives in ``mindvla/supervision/parse.py``.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import torch

from mindvla.errors import UserError
from mindvla.teachers.vggt import TeacherLoadError, load_failure

PROMPT = (
    "A robot arm must carry out this instruction: \"{instruction}\"\n"
    "List the objects the robot acts on or places things relative to, in the order it uses them, "
    "as short noun phrases copied from the instruction. Answer with a JSON list of strings only, "
    "for example [\"black bowl\", \"plate\"]."
)
MAX_TARGETS = 8


class ParserAnswerError(UserError):
    """The parser model's answer is not a usable JSON list of phrases."""


def parse_answer(text: str, instruction: str = "", source: str = "qwen") -> list[str]:
    """The first JSON list of 1..8 non-empty strings in ``text`` (lower-cased, stripped), else an error."""
    text = re.sub(r"<think>.*?</think>", "", text, flags=re.S)
    for m in re.finditer(r"\[[^\[\]]*\]", text):
        try:
            items = json.loads(m.group(0))
        except json.JSONDecodeError:
            continue
        if (isinstance(items, list) and 1 <= len(items) <= MAX_TARGETS
                and all(isinstance(s, str) and s.strip() for s in items)):
            return [" ".join(s.lower().split()) for s in items]
    shown = " ".join(text.split())[:80]
    raise ParserAnswerError(f"{source}: unparsable answer for {instruction!r} (want a JSON list of phrases): {shown!r}")


class QwenParser:
    """``parse(instruction) -> [phrase, ...]`` in the order the targets are used."""

    def __init__(self, model, tokenizer, device: str = "cpu", max_new_tokens: int = 64, source: str = "qwen"):
        self.model = model.to(device).eval().requires_grad_(False)
        self.tokenizer = tokenizer
        self.device = device
        self.max_new_tokens = max_new_tokens
        self.source = source

    def prompt(self, instruction: str) -> str:
        text = PROMPT.format(instruction=instruction.strip())
        if getattr(self.tokenizer, "chat_template", None):
            return self.tokenizer.apply_chat_template([{"role": "user", "content": text}], tokenize=False,
                                                      add_generation_prompt=True)
        return f"<|im_start|>user\n{text}<|im_end|>\n<|im_start|>assistant\n"  # Qwen's ChatML by hand

    @torch.no_grad()
    def answer(self, instruction: str) -> str:
        tok = self.tokenizer([self.prompt(instruction)], return_tensors="pt").to(self.device)
        pad = self.tokenizer.pad_token_id if self.tokenizer.pad_token_id is not None else self.tokenizer.eos_token_id
        out = self.model.generate(input_ids=tok["input_ids"], attention_mask=tok["attention_mask"], do_sample=False,
                                  max_new_tokens=self.max_new_tokens, pad_token_id=pad)
        return self.tokenizer.decode(out[0, tok["input_ids"].shape[1]:], skip_special_tokens=True)

    def parse(self, instruction: str) -> list[str]:
        return parse_answer(self.answer(instruction), instruction, self.source)


def load_qwen_parser(path: str | Path, device: str = "cpu") -> QwenParser:
    from transformers import AutoTokenizer, Qwen3VLForConditionalGeneration

    path = Path(path)
    if not path.is_dir():
        raise TeacherLoadError(f"{path}: Qwen3-VL directory not found")
    try:
        model = Qwen3VLForConditionalGeneration.from_pretrained(str(path), local_files_only=True)
        tokenizer = AutoTokenizer.from_pretrained(str(path), local_files_only=True)
    except Exception as e:  # noqa: BLE001 - whatever transformers raises, it is the user's directory
        raise load_failure(path, "Qwen3VLForConditionalGeneration directory with a tokenizer", e) from None
    return QwenParser(model, tokenizer, device, source=f"qwen:{path}")
