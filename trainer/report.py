"""The certificate figures as a markdown page (``ultraslow certify --markdown``)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from controller.nn_policy import load_model
from trainer.plots import plot_frobenius

_AXES = ("p_x", "p_y", "p_z", "v_x", "v_y", "v_z", "R_x", "R_y", "R_z", "w_x", "w_y", "w_z")
_UNITS = ("mm", "mm", "mm", "m/s", "m/s", "m/s", "mrad", "mrad", "mrad", "rad/s", "rad/s", "rad/s")
_MUL = (1e3, 1e3, 1e3, 1, 1, 1, 1e3, 1e3, 1e3, 1, 1, 1)


def _ext(ext: Any) -> list[str]:
    if ext is None:
        return ["-"] * 12
    return [f"{float(v) * m:.0f}" if m > 1 else f"{float(v):.2f}" for v, m in zip(ext, _MUL, strict=True)]


def _g(v: Any, fmt: str = ".3g") -> str:
    return "-" if v is None else format(float(v), fmt)


def certificate_markdown(results: dict[str, dict], out_dir: Path) -> str:
    """Tables of each network's certificate against the force-limited teacher's, and the ADMM
    Frobenius curve of each network (PNG written into ``out_dir``)."""
    lines = ["Each network's certificate is re-derived from its weights and stored nominal plant "
             "(`trainer.roa`): the decay σ is built into LMI (5), the certificate is accepted when the decay "
             "rate recovered from (P, Λ) alone is at least σ/2 and every sampled state of the ellipsoid passes "
             "with the real tanh network (sector bounds, force set, V decreasing). The teacher is the same LQR "
             "feedback kept linear inside the Table I box and the whole force set (f_z ≥ 5 N, f_z ≤ 300 N, "
             "friction pyramid μ = 0.8), certified by the same rule.", "",
             "| pair | accepted | σ_cert [1/s] | layer scales (s1, s2) | search | volume / teacher "
             "| per-axis ratio | lmi_min_eig (reported) | matches stored |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in results.values():
        c = r.get("comparison", {})
        s = r.get("search", {})
        lines.append(
            f"| {r.get('pair')} | {'yes' if r.get('feasible') else 'no: ' + str(r.get('reason'))} "
            f"| {_g(r.get('sigma_cert_per_s'), '.4f')} | {r.get('vbar_scales')} "
            f"| {'widened to the grid' if s.get('widened') else 'at the trained scales'} "
            f"| {_g(c.get('volume_ratio_nn_over_teacher'))} | {_g(c.get('per_axis_ratio_geomean'))} "
            f"| {_g(r.get('lmi_min_eig'))} | {r.get('matches_stored', {}).get('agrees')} |")
    lines += ["", "Half-widths of the certified ellipsoids along each error axis (the largest |e_i| on the ellipsoid):",
              "", "| region | " + " | ".join(f"{a} [{u}]" for a, u in zip(_AXES, _UNITS, strict=True)) + " |",
              "|---|" + "---|" * 12]
    for r in results.values():
        lines.append(f"| {r.get('pair')} network | " + " | ".join(_ext(r.get("extent"))) + " |")
        t = r.get("teacher", {})
        lines.append(f"| {r.get('pair')} teacher | " + " | ".join(_ext(t.get("extent"))) + " |")
    lines += ["", "## Plants beyond the nominal one", "",
              "Does each certificate's own (P, Λ) also certify the plants the gait meets (`trainer.family`: the "
              "support line moved ±10 cm along and across, +2 kg at 5 cm off the CoM ahead, behind, left, right; "
              "then the same family halved, up to three times)? Certified decay rate at each vertex [1/s]. A network "
              "whose file records a family was certified jointly over it instead (one (P, Λ) for every vertex):", ""]
    for r in results.values():
        fam = r.get("family") or {}
        if fam.get("family"):
            f = fam["family"]
            lines.append(f"* {r.get('pair')}: certified over the support line "
                         f"±{f['support_line_offset_m'] * 100:.3g} cm and +{f['added_mass_kg'][1]:g} kg at "
                         f"{f['com_offset_m'] * 100:.3g} cm ({fam.get('method')}).")
        for t in fam.get("tried", []):
            f = t["family"]
            cells = ", ".join(f"{v['name']} {_g(v['sigma_cert_per_s'])}" for v in t["vertices"][1:])
            lines.append(f"* {r.get('pair')}, ±{f['support_line_offset_m'] * 100:.3g} cm / +{f['added_mass_kg'][1]:g} "
                         f"kg: {'all pass' if t['all_pass'] else 'fails'} ({cells})")
    lines += ["", "## ADMM: the Frobenius term per macro-iteration (the paper's Fig. 3)", ""]
    for path, r in results.items():
        _, _, meta = load_model(path)
        adm = meta.get("admm", {})
        log = adm.get("curve")
        if not log:
            lines.append(f"{r.get('pair')}: the model file records no ADMM curve.")
            continue
        png = out_dir / f"{r.get('pair')}_frobenius.png"
        plot_frobenius(log, png, title=f"{r.get('pair')}: ‖ÑQ − L‖_F per ADMM macro-iteration",
                       init_frobenius=(adm.get("init") or {}).get("frobenius"), tol_rel=0.08)
        lines += [f"![{r.get('pair')} Frobenius curve]({png.name})", "",
                  f"{r.get('pair')}: {adm.get('n_iter')} macro-iterations, "
                  f"{'converged (relative change < 0.08)' if adm.get('converged') else 'not converged'}, "
                  f"layer scales {adm.get('scales')}.", ""]
    return "\n".join(lines) + "\n"
