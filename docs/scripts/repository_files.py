"""MkDocs hook: files from elsewhere in the repository as pages of the site, and links that leave docs/.

The site's home page is the README, its changelog CHANGELOG.md and its notebooks notebooks/*.ipynb
(rendered by mkdocs-jupyter from their stored outputs); none of them lives in docs/. They are added
as pages at the places named in `REPOSITORY_PAGES` and `REPOSITORY_PAGE_GLOBS`, read from where they
are, so there is no copy to keep up to date.

Their links, and those of the pages in docs/, are written for GitHub: relative to the file's place in
the repository (`docs/averaging.md` in the README, `../benchmarks/yade.py` in docs/performance.md).
This hook resolves every relative link of a Markdown page the same way, before MkDocs checks it:

- a link into docs/ becomes a link to that page of the site (the README's `docs/averaging.md#...`
  becomes `averaging.md#...`), anchor kept;
- a link to another file of the repository becomes a link to a copy of that file, served by the
  site under `repository/` (`repository/benchmarks/yade.py`);
- anything else (an absolute URL, an anchor, a target that does not exist) is left as written, so
  MkDocs reports a broken link as it always does (a warning; an error under `mkdocs build --strict`).

It also keeps the nav files that mkdocs-literate-nav reads (the generated api/SUMMARY.md) out of the site.
"""

from __future__ import annotations

import posixpath
import re
import urllib.parse
from pathlib import Path
from xml.etree import ElementTree

import markdown
from mkdocs.config.defaults import MkDocsConfig
from mkdocs.plugins import event_priority
from mkdocs.structure.files import File, Files, InclusionLevel
from mkdocs.structure.pages import Page

# Site page → the repository file it shows.
REPOSITORY_PAGES = {"index.md": "README.md", "changelog.md": "CHANGELOG.md"}
# Repository files shown at the same path in the site.
REPOSITORY_PAGE_GLOBS = ("notebooks/*.ipynb",)
# Where the site serves copies of the other repository files that pages link to.
COPIES_DIR = "repository"

# Loose scan of Markdown for link targets (inline and reference-style); a false match only adds a copy.
_LINK_TARGET = re.compile(r"\]\(\s*<?([^)\s>]+)|^\s{0,3}\[[^\]]+\]:\s*<?(\S+?)>?(?:\s|$)", re.MULTILINE)

_state: dict = {"origins": {}, "copies": set(), "docs_prefix": "docs", "page": None}


def _repository_root(config: MkDocsConfig) -> Path:
    return Path(config.config_file_path).resolve().parent


def _resolve(origin: str, target: str) -> str | None:
    """The repository path a relative link `target` in the repository file `origin` points to, or None."""
    parts = urllib.parse.urlsplit(target)
    if parts.scheme or parts.netloc or not parts.path or parts.path.startswith("/"):
        return None
    path = posixpath.normpath(posixpath.join(posixpath.dirname(origin), urllib.parse.unquote(parts.path)))
    if path == ".." or path.startswith("../"):
        return None
    return path


@event_priority(50)  # before mkdocs-jupyter, which must see the notebooks among the files
def on_files(files: Files, config: MkDocsConfig) -> Files:
    root = _repository_root(config)
    docs_prefix = Path(config.docs_dir).resolve().relative_to(root).as_posix()
    pages = dict(REPOSITORY_PAGES)
    for src_uri, origin in REPOSITORY_PAGES.items():
        files.append(File.generated(config, src_uri, abs_src_path=str(root / origin)))
    for pattern in REPOSITORY_PAGE_GLOBS:
        for path in sorted(root.glob(pattern)):
            relative = path.relative_to(root).as_posix()
            pages[relative] = relative
            # A file whose source directory is the repository's root, not a generated one: mkdocs-jupyter
            # finds a notebook by its `src_dir`.
            files.append(
                File(relative, src_dir=str(root), dest_dir=config.site_dir, use_directory_urls=config.use_directory_urls)
            )

    origins = {}
    for file in files.documentation_pages():
        origins[file.src_uri] = pages.get(file.src_uri, f"{docs_prefix}/{file.src_uri}")

    copies = set()
    for file in files.documentation_pages():
        if not file.src_uri.endswith(".md"):
            continue
        for match in _LINK_TARGET.finditer(file.content_string):
            path = _resolve(origins[file.src_uri], match.group(1) or match.group(2))
            if path is None or path == docs_prefix or path.startswith(docs_prefix + "/") or path in copies:
                continue
            if (root / path).is_file():
                copies.add(path)
                files.append(File.generated(config, f"{COPIES_DIR}/{path}", abs_src_path=str(root / path)))

    _state.update(origins=origins, copies=copies, docs_prefix=docs_prefix)
    return files


def on_nav(nav, config: MkDocsConfig, files: Files):
    # mkdocs-literate-nav reads the generated api/SUMMARY.md for the nav and leaves it a page outside
    # the nav; the site has no use for it.
    for file in files.documentation_pages():
        if posixpath.basename(file.src_uri) == "SUMMARY.md":
            file.inclusion = InclusionLevel.EXCLUDED
    return nav


def on_config(config: MkDocsConfig) -> MkDocsConfig:
    config.markdown_extensions.append(_RepositoryLinks())
    return config


def on_page_markdown(markdown_text: str, page: Page, config: MkDocsConfig, files: Files) -> str:
    _state["page"] = page.file.src_uri
    return markdown_text


def _rewrite(target: str) -> str:
    page = _state["page"]
    origin = _state["origins"].get(page)
    if origin is None:
        return target
    path = _resolve(origin, target)
    if path is None:
        return target
    prefix = _state["docs_prefix"] + "/"
    if path.startswith(prefix):
        site_path = path[len(prefix):]
    elif path in _state["copies"]:
        site_path = f"{COPIES_DIR}/{path}"
    else:
        return target
    parts = urllib.parse.urlsplit(target)
    relative = posixpath.relpath(site_path, posixpath.dirname(page) or ".")
    if parts.path.endswith("/") and not relative.endswith("/"):
        relative += "/"
    return urllib.parse.urlunsplit(("", "", urllib.parse.quote(relative), parts.query, parts.fragment))


class _LinkTreeprocessor(markdown.treeprocessors.Treeprocessor):
    def run(self, root: ElementTree.Element) -> None:
        for element in root.iter():
            for attribute in ("href", "src"):
                value = element.get(attribute)
                if value:
                    element.set(attribute, _rewrite(value))


class _RepositoryLinks(markdown.Extension):
    def extendMarkdown(self, md: markdown.Markdown) -> None:
        # After the inline patterns have made the links (priority 20), before MkDocs checks and
        # rewrites them (priority 0).
        md.treeprocessors.register(_LinkTreeprocessor(md), "repository_links", 10)
