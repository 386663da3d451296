"""Instruction parser on Qwen3-VL (``Qwen3VLForConditionalGeneration`` + tokenizer, from a local directory).

A fixed prompt asks for the objects the robot manipulates, in the order it manipulates them (the targets),
and apart from them the places it puts them (the destinations), as a JSON object of short noun phrases;
decoding is greedy (deterministic). The answer must contain ``{"targets": [1..8 phrases], "destinations":
[0..8 phrases]}`` (a bare JSON list is read as the targets), otherwise ``ParserAnswerError`` says which
instruction and what came back. The embedded (no-weights)
parser lives in ``mindvla/supervision/parse.py``.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import torch

from mindvla.errors import UserError
from mindvla.supervision.parse import Roles
from mindvla.teachers.vggt import TeacherLoadError, load_failure

PROMPT = (
    "A robot arm must carry out this instruction: \"{instruction}\"\n"
    "List the objects the robot grasps, moves, pushes, opens, closes or turns, in the order it manipulates "
    "them (\"targets\"), and separately the objects or places it puts them on, in or next to "
    "(\"destinations\"), as short noun phrases copied from the instruction. Answer with JSON only, for example "
    "{{\"targets\": [\"potato\", \"banana\"], \"destinations\": [\"basket\"]}}."
)
MAX_TARGETS = 8


class ParserAnswerError(UserError):
    """The parser model's answer is not a usable JSON list of phrases."""


def _phrases(items: Any, least: int) -> list[str] | None:
    if (isinstance(items, list) and least <= len(items) <= MAX_TARGETS
            and all(isinstance(s, str) and s.strip() for s in items)):
        return [" ".join(s.lower().split()) for s in items]
    return None


def parse_roles_answer(text: str, instruction: str = "", source: str = "qwen") -> Roles:
    """The first ``{"targets": [...], "destinations": [...]}`` object in ``text`` (phrases lower-cased), else
    the first JSON list of 1..8 phrases as the targets, else an error naming the instruction."""
    text = re.sub(r"<think>.*?</think>", "", text, flags=re.S)
    for m in re.finditer(r"\{[^{}]*\}", text):
        try:
            obj = json.loads(m.group(0))
        except json.JSONDecodeError:
            continue
        if isinstance(obj, dict):
            targets, dests = _phrases(obj.get("targets"), 1), _phrases(obj.get("destinations", []), 0)
            if targets is not None and dests is not None:
                return Roles(targets, dests)
    bare = re.sub(r"\{[^{}]*\}", " ", text)  # a list inside an unusable object is not a bare answer
    for m in re.finditer(r"\[[^\[\]]*\]", bare):
        try:
            targets = _phrases(json.loads(m.group(0)), 1)
        except json.JSONDecodeError:
            continue
        if targets is not None:
            return Roles(targets, [])
    shown = " ".join(text.split())[:80]
    raise ParserAnswerError(f"{source}: unparsable answer for {instruction!r} (want a JSON object of targets and "
                            f"destinations): {shown!r}")


def parse_answer(text: str, instruction: str = "", source: str = "qwen") -> list[str]:
    """The targets of ``parse_roles_answer``."""
    return parse_roles_answer(text, instruction, source).targets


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

    def roles(self, instruction: str) -> Roles:
        return parse_roles_answer(self.answer(instruction), instruction, self.source)

    def parse(self, instruction: str) -> list[str]:
        return self.roles(instruction).targets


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
