"""Trained teachers: small twins of the real architectures, trained on synthetic scenes, shipped in the box.

``primeify.teachers.pretrained("vggt")`` is the shipped VGGT teacher (a model ready to wrap);
``primeify teacher train --backbone vggt --out DIR`` reproduces a shipped teacher from its seed;
`load_teacher` reads one (weights checked against its card); `shipped_teacher_dir` finds the one
shipped for a backbone; `evaluate_teacher` measures one on held-out scenes against trivial baselines.
"""

from .card import (
    describe_teacher,
    is_teacher_dir,
    load_teacher,
    pretrained,
    read_card,
    save_teacher,
    shipped_teacher_dir,
)
from .config import TEACHER_NAMES, build_model, teacher_config
from .evaluate import evaluate_teacher, format_teacher_table
from .run import train_teacher

__all__ = [
    "TEACHER_NAMES", "teacher_config", "build_model",
    "pretrained", "save_teacher", "load_teacher", "read_card", "is_teacher_dir", "shipped_teacher_dir", "describe_teacher",
    "evaluate_teacher", "format_teacher_table", "train_teacher",
]
