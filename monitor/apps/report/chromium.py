"""Headless Chromium for the report: find the binary, run it on a page (screenshots,
DOM dumps in the tests), print the page to PDF."""

from __future__ import annotations

import os
import shutil
import subprocess
import tempfile
from pathlib import Path

from monitor.apps.report.markup import ReportError

CHROMIUM_NAMES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable", "chrome")
CHROMIUM_FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--no-first-run", "--disable-background-networking",
                  "--disable-component-update", "--disable-sync", "--disable-quic")


def find_chromium() -> str | None:
    """Path of a Chromium/Chrome binary ($SPIRALWATCH_CHROMIUM, then PATH), or None."""
    env = os.environ.get("SPIRALWATCH_CHROMIUM")
    if env:
        return env if Path(env).exists() else shutil.which(env)
    for name in CHROMIUM_NAMES:
        p = shutil.which(name)
        if p:
            return p
    return None


def chromium_run(html_path, *args, chromium=None, timeout=120.0, window="1280,4000") -> subprocess.CompletedProcess:
    """Run headless Chromium on ``html_path`` with ``args`` (e.g. ``--screenshot=...``),
    with a throw-away profile and no network services."""
    exe = chromium or find_chromium()
    if exe is None:
        raise ReportError("Chromium not found (install Debian's `chromium` package, or set SPIRALWATCH_CHROMIUM)")
    url = Path(html_path).resolve().as_uri()
    with tempfile.TemporaryDirectory(prefix="spiralwatch-chromium-") as prof:
        cmd = [exe, *CHROMIUM_FLAGS, f"--user-data-dir={prof}", f"--window-size={window}", *args, url]
        try:
            return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, check=False)
        except subprocess.TimeoutExpired as err:
            raise ReportError(f"Chromium did not finish within {timeout:.0f} s") from err


def print_pdf(html_path, pdf_path, chromium=None, timeout=120.0) -> Path:
    """Print the HTML report to PDF with headless Chromium (A4, no header/footer)."""
    pdf_path = Path(pdf_path).resolve()
    r = chromium_run(html_path, f"--print-to-pdf={pdf_path}", "--no-pdf-header-footer", chromium=chromium,
                     timeout=timeout)
    if not pdf_path.exists() or pdf_path.stat().st_size == 0:
        raise ReportError(f"Chromium did not write {pdf_path} (exit {r.returncode}): {r.stderr.strip()[-400:]}")
    return pdf_path
