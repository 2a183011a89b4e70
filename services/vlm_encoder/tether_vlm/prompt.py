"""The structured embodiment prompt (MODEL.md section 4): one field per line, fixed order."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Prompt:
    """Empty string / 0 = field absent (the line is left out, as in training-time dropout)."""

    embodiment: str = ""
    instruction: str = ""
    speed: int = 0                 # episode length in policy steps
    fps: int = 0
    camera_view_direction: str = ""

    @classmethod
    def from_proto(cls, p) -> "Prompt":  # p: tether.v1.PromptFields
        return cls(embodiment=p.embodiment, instruction=p.instruction, speed=int(p.speed),
                   fps=int(p.fps), camera_view_direction=p.camera_view_direction)


def bin_speed(steps: int) -> int:
    """Episode length binned to a multiple of 500 (nearest; at least 500 when present)."""
    return max(500, int(round(steps / 500.0)) * 500) if steps > 0 else 0


def prompt_text(p: Prompt, *, history_images: int = 0, current_images: int = 0) -> str:
    """Render the prompt. With history frames, an image-count note ends the instruction so the
    model can tell the prepended history frames from the current views."""
    instruction = p.instruction
    if history_images:
        note = (f"(The first {history_images} image(s) are earlier frames of this episode, "
                f"oldest first; the last {current_images} are the current views.)")
        instruction = f"{instruction} {note}".strip()
    lines = []
    if p.embodiment:
        lines.append(f"embodiment: {p.embodiment}")
    if instruction:
        lines.append(f"instruction: {instruction}")
    if p.speed:
        lines.append(f"speed: {bin_speed(p.speed)}")
    if p.fps:
        lines.append(f"fps: {p.fps}")
    if p.camera_view_direction:
        lines.append(f"camera view direction: {p.camera_view_direction}")
    return "\n".join(lines)
