"""Screenshot of the live preview page while `mocapd demo` runs on the real footage.

    .venv/bin/python tools/screenshot_preview.py docs/preview.png

Starts the demo, reads the preview URL it prints, opens the page in headless
Chromium (Debian's package, driven over the DevTools protocol) and saves a PNG
once frames and poses are being drawn. Used for the README's screenshot.
"""

from __future__ import annotations

import re
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tests.cdp import Browser  # noqa: E402


def main(out: str = "docs/preview.png", *demo_args: str) -> int:
    cmd = [str(ROOT / ".venv/bin/mocapd"), "demo", "--out", "out/demo-shot", "--no-video", *demo_args]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT)
    url = None
    try:
        for line in proc.stdout:
            print(line, end="")
            m = re.search(r"preview: (http://\S+)", line)
            if m:
                url = m.group(1)
                break
        if url is None:
            print("the demo printed no preview URL", file=sys.stderr)
            return 1
        b = Browser()
        try:
            b.navigate(url)
            b.wait_for("document.querySelector('#cameras canvas') && (window.__poses || 0) > 5", timeout=120)
            time.sleep(1.5)
            b.screenshot(ROOT / out)
            print(f"wrote {out}")
        finally:
            b.close()
    finally:
        proc.terminate()
        proc.wait(10)
    return 0


if __name__ == "__main__":
    sys.exit(main(*sys.argv[1:]))
