"""Screenshots of the operators' dashboard for a real data root (the pictures in the README).

Serves the dashboard of HOME on a free loopback port, opens a batch page (and optionally one
sequence's detail view) in headless Debian chromium, and saves full-page PNGs.

    python docs/screenshot.py --home /work/exp/batch20-home --batch bench-2w \
        --out docs/dashboard_batch.png --detail bench-00-box-checker --detail-out docs/dashboard_batch_detail.png
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

CHROMIUM = Path("/usr/bin/chromium")


def load_every_image(page) -> None:
    """Lazy thumbnails below the fold load only when scrolled to: make them eager and wait."""
    page.wait_for_load_state("networkidle")
    page.locator("img").evaluate_all("els => els.forEach(e => { e.loading = 'eager'; })")
    page.wait_for_function("Array.from(document.images).every(i => i.complete)")
    page.wait_for_load_state("networkidle")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--home", type=Path, required=True)
    parser.add_argument("--batch", required=True, help="batch name (the dashboard's batch list)")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--detail", help="a capture id whose detail view to capture as well")
    parser.add_argument("--detail-out", type=Path)
    parser.add_argument("--width", type=int, default=1280)
    args = parser.parse_args()
    os.environ["HOSTPG_HOME"] = str(args.home.resolve())
    from playwright.sync_api import sync_playwright

    from flows.dashboard import make_server
    from storage.settings import get_settings

    if not CHROMIUM.exists():
        sys.exit(f"{CHROMIUM} is missing: run deploy/install_system_deps.sh")
    with make_server(get_settings(), "127.0.0.1", 0) as server, sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), args=["--no-sandbox"], headless=True)
        page = browser.new_page(viewport={"width": args.width, "height": 900})
        page.goto(f"{server.url}/batch/{args.batch}")
        load_every_image(page)
        page.screenshot(path=str(args.out), full_page=True)
        print(args.out)
        if args.detail:
            page.goto(f"{server.url}/batch/{args.batch}/capture/{args.detail}")
            load_every_image(page)
            out = args.detail_out or args.out.with_name(args.out.stem + "_detail.png")
            page.screenshot(path=str(out), full_page=True)
            print(out)
        browser.close()


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    main()
