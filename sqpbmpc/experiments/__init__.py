"""Experiments: closed-loop runs, the paper's reproduction, reports and their files."""

from .io import atomic_write_text, prepare_output_dir
from .runner import CaseSpec, run_case

__all__ = ["CaseSpec", "run_case", "atomic_write_text", "prepare_output_dir"]
