"""One line of a run's truth (:mod:`envs.flatness`), printed beside RNI by the commands and the
experiments."""

from __future__ import annotations

import math

__all__ = ["truth_text"]


def _pct(x) -> str:
    return "—" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{100 * x:.0f} %"


#: :data:`envs.flatness.FLAWS` but the first, as the summary names them
_FLAWS = (
    ("off_table", "off the table's edge"),
    ("fold", "folded"),
    ("outline", "only at the outline"),
    ("wrinkle", "a wrinkle inside the outline"),
)


def truth_text(s: dict) -> str:
    """The truth part of :meth:`envs.tasks.FlattenTask.summarize`'s summary ``s``: how many
    episodes were ever and finally truly flat (and in how many actions), the premature halts,
    the final wrinkle and fold deficits, what the actions did and what is left at the end."""
    true = s.get("rni_true_mean", math.nan)
    flaws = s.get("final_flaws", {})
    return (
        f"truly flat {_pct(s.get('truly_flat'))} (within 12 actions {_pct(s.get('truly_flat_within_12'))}, "
        f"at the end {_pct(s.get('final_truly_flat'))}; "
        f"actions until then {'—' if math.isnan(true) else f'{true:.2f}'}), "
        f"premature halts {_pct(s.get('premature_halt_rate'))}, "
        f"final wrinkle deficit {s.get('final_wrinkle_deficit', math.nan):.4f}, "
        f"fold deficit {s.get('final_fold_deficit', math.nan):.4f}, largest wrinkle "
        f"{1e3 * s.get('final_max_excess_length', math.nan):.1f} mm (inside the outline "
        f"{1e3 * s.get('final_max_inner_excess_length', math.nan):.1f} mm; at the edge in "
        f"{_pct(s.get('final_largest_at_edge'))}); actions flatter "
        f"{_pct(s.get('actions_flatter'))}, unchanged {_pct(s.get('actions_unchanged'))}, "
        f"worse {_pct(s.get('actions_worse'))}; folded starts {_pct(s.get('folded_starts'))}, "
        f"halted at once {_pct(s.get('halted_at_once'))}; not truly flat at the end for "
        + ", ".join(f"{_pct(flaws.get(k))} {what}" for k, what in _FLAWS)
    )
