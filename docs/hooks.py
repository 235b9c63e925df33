"""mkdocs hooks: the pages that live outside docs/ join the site, links resolve as on GitHub, and
the configuration keys get a page generated from their help.

The repository's README is the home page, and benchmarks/README.md and results/*/README.md keep
their repository paths on the site. They are read where they are, never copied into docs/.
Every page links as it does on GitHub (the README to ``docs/usage.md``, a docs page to
``../results/paper/README.md``); ``on_page_markdown`` rewrites each relative link to the
linked file's place on the site, so ``mkdocs build --strict`` still fails on a link to a file
the site does not hold (a source file, a typo). ``config-keys.md`` is written from
``unrest.config.field_help``, the text ``unrest fit --help`` prints, so it cannot drift.
"""

from __future__ import annotations

import posixpath
import re
from pathlib import Path
from typing import Any

from mkdocs.structure.files import File, Files

ROOT = Path(__file__).resolve().parents[1]
DOCS = "docs/"

# A Markdown link or image target that is a relative path: not a URL, an anchor or absolute.
_LINK = re.compile(r"(\]\()(?![a-z][a-z0-9+.-]*:|#|/)([^)\s#]+)")


def _outside_pages() -> dict[str, str]:
    """Repository path -> site path of every page outside docs/."""
    pages = {"README.md": "index.md", "benchmarks/README.md": "benchmarks/README.md"}
    for readme in sorted(ROOT.glob("results/*/README.md")):
        path = readme.relative_to(ROOT).as_posix()
        pages[path] = path
    return pages


def _linked_assets(page: str) -> list[str]:
    """Repository paths of the files other than pages (figures) that ``page`` links to."""
    folder = posixpath.dirname(page)
    targets = (
        posixpath.normpath(posixpath.join(folder, link))
        for _, link in _LINK.findall((ROOT / page).read_text())
    )
    return [t for t in targets if not t.endswith(".md") and (ROOT / t).is_file()]


# Repository path -> site path of everything the hook adds; filled by on_files.
_SITE: dict[str, str] = {}


def _config_keys_page() -> str:
    from unrest.config import FitConfig, field_help

    lines = [
        "# Configuration keys",
        "",
        "Every key of `unrest fit --set KEY=VALUE` (a dotted key, a JSON value) and of",
        "`--config FILE` (the same keys, nested), with its meaning and default, as",
        "`unrest fit --help` prints them. `unrest evaluate --set` takes the `planner.` keys",
        "without their prefix (`--set guided=false`), and TT's search keys (`beam`, `horizon`,",
        "`expand`).",
    ]
    section = None
    for key, text in field_help(FitConfig).items():
        head = key.split(".")[0] if "." in key else "general"
        if head != section:
            section = head
            lines += ["", f"## {head}", "", "| key | meaning |", "|---|---|"]
        lines.append(f"| `{key}` | {text.replace('|', '&#124;')} |")
    return "\n".join(lines) + "\n"


def on_files(files: Files, config: Any) -> Files:
    files.append(File.generated(config, "config-keys.md", content=_config_keys_page()))
    for page, site in _outside_pages().items():
        _SITE[page] = site
        files.append(File.generated(config, site, abs_src_path=str(ROOT / page)))
        for asset in _linked_assets(page):
            _SITE[asset] = asset
            files.append(File.generated(config, asset, abs_src_path=str(ROOT / asset)))
    return files


def _repo_path(site: str) -> str:
    for repo, on_site in _SITE.items():
        if on_site == site:
            return repo
    return DOCS + site


def _site_path(repo: str) -> str | None:
    if repo in _SITE:
        return _SITE[repo]
    return repo.removeprefix(DOCS) if repo.startswith(DOCS) else None


def on_page_markdown(markdown: str, page: Any, config: Any, files: Files) -> str:
    site = page.file.src_uri
    repo = _repo_path(site)

    def rewrite(match: re.Match[str]) -> str:
        target = posixpath.normpath(posixpath.join(posixpath.dirname(repo), match[2]))
        on_site = _site_path(target)
        if on_site is None:  # leaves the site: left as written, for strict mode to report
            return match[0]
        return match[1] + posixpath.relpath(on_site, posixpath.dirname(site) or ".")

    return _LINK.sub(rewrite, markdown)
