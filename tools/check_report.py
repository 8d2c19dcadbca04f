"""Open an evaluation report in a real headless Chromium, check that every figure and
animation loads, and take a screenshot.

    python tools/check_report.py REPORT_DIR [--screenshot report.png] [--chromium /usr/bin/chromium]

Chromium comes from the OS packages (Debian: `apt-get install chromium`); CI does not
install it, so this is a script to run by hand, not a test. It loads a copy of
index.html with a few lines of JavaScript added that, once the page has loaded, write
each <img>'s decoded size into the page; `--dump-dom` then shows whether Chromium
decoded every PNG and GIF. Exit status 0 when all loaded, 1 otherwise.
"""

from __future__ import annotations

import argparse
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

PROBE = """<script>
window.addEventListener("load", () => {
  const out = document.createElement("pre");
  out.id = "aec-image-check";
  out.textContent = Array.from(document.images).map(
    i => `${i.getAttribute("src")} ${i.complete} ${i.naturalWidth}x${i.naturalHeight}`).join("\\n");
  document.body.appendChild(out);
});
</script>"""
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking", "--no-first-run",
         "--disable-component-update", "--disable-sync", "--hide-scrollbars", "--virtual-time-budget=10000"]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("report", type=Path)
    parser.add_argument("--screenshot", type=Path, default=Path("report-screenshot.png"))
    parser.add_argument("--chromium", default=shutil.which("chromium") or shutil.which("chromium-browser") or "")
    args = parser.parse_args(argv)
    index = args.report / "index.html"
    if not index.is_file():
        print(f"error: no index.html in {args.report}", file=sys.stderr)
        return 2
    if not args.chromium:
        print("error: no Chromium found (apt-get install chromium, or --chromium PATH)", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory() as profile:
        probe = args.report / ".check_index.html"  # beside the figures, so relative paths resolve
        probe.write_text(index.read_text().replace("</body>", PROBE + "</body>"))
        try:
            common = [args.chromium, *FLAGS, f"--user-data-dir={profile}"]
            dom = subprocess.run([*common, "--dump-dom", probe.resolve().as_uri()], capture_output=True, text=True,
                                 timeout=120).stdout
            subprocess.run([*common, f"--screenshot={args.screenshot.resolve()}", "--window-size=1280,4000",
                            index.resolve().as_uri()], capture_output=True, timeout=120, check=True)
        finally:
            probe.unlink(missing_ok=True)
    found = re.search(r'<pre id="aec-image-check">(.*?)</pre>', dom, re.S)
    if not found:
        print("error: the page did not finish loading in Chromium", file=sys.stderr)
        return 1
    rows = [line.split() for line in found.group(1).strip().splitlines()]
    broken = [r[0] for r in rows if r[1] != "true" or r[2].startswith("0x")]
    for src, _complete, size in rows:
        print(f"{'ok  ' if src not in broken else 'FAIL'} {src} {size}")
    print(f"{len(rows) - len(broken)} of {len(rows)} images decoded; screenshot {args.screenshot}")
    return 1 if broken or not rows else 0


if __name__ == "__main__":
    sys.exit(main())
