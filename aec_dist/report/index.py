"""The report's page: index.html with the test error, the episodes to sub-pixel, the
recovery after each perturbation, and every figure with its caption."""

from __future__ import annotations

import html
from pathlib import Path

from aec_dist.report.figures import UNITS
from aec_dist.sim.head import JOINTS


def _or(value, text: str):
    return text if value is None else value


def write_index(out: Path, figures: dict[str, str], results: dict, curves: dict, source: str) -> None:
    test = results["test_error"]
    rows = "".join(f"<tr><td>{j}</td><td>{test[j]:.3f} {UNITS[j]}</td></tr>" for j in JOINTS)
    sub = "".join(f"<li>reward &quot;{html.escape(r)}&quot;: " + ", ".join(
        f"{k} {v if v is not None else 'not reached'}" for k, v in c["episodes_to_subpixel"].items()) + "</li>"
        for r, c in curves.items())
    body = "".join(f'<figure><img src="{name}" width="100%"><figcaption>{html.escape(caption)}</figcaption></figure>'
                   for name, caption in figures.items())
    fmt = lambda e: " / ".join(f"{e[j]:.2f}" for j in JOINTS) if e else "-"  # noqa: E731
    recoveries = "".join(
        f"<tr><td>{html.escape(str(run['seed']))}</td><td>{r['step']}</td><td>{html.escape(r['perturbation'])}</td>"
        f"<td>{fmt(r['before'])}</td><td>{_or(r['episodes_to_stay_below_1'], 'not within the run')}</td>"
        f"<td>{fmt(r['last'])}</td></tr>"
        for c in curves.values() for run in c["runs"] for r in run.get("recovery", []))
    (out / "index.html").write_text(
        f"<!doctype html><html><head><meta charset='utf-8'><title>aec_dist evaluation</title></head><body>"
        f"<h1>aec_dist evaluation</h1><p>{html.escape(source)}; {test['n_stimuli']} test stimuli at "
        f"{test['distance']} m.</p><h2>Test error (after {test['iterations']} greedy iterations from "
        f"{len(test['starts'])} start errors, ±0.5 … ±4; mean over runs)</h2><table>{rows}</table>"
        + (f"<h2>Episodes to sub-pixel (first test from which all later ones are &lt; 1)</h2><ul>{sub}</ul>"
           if curves else "")
        + ("<h2>Recovery after each perturbation (test error pan / tilt / vergence)</h2><table><tr><th>seed</th>"
           "<th>episode</th><th>change</th><th>before</th><th>episodes until it stays &lt; 1</th><th>last</th></tr>"
           f"{recoveries}</table>" if recoveries else "") + f"{body}</body></html>\n")
