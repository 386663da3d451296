"""mindvla: reproduce and extend Mind-VLA (instruction-aware spatial representation alignment for VLAs)."""

__version__ = "0.1.0"
