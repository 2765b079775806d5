"""mkdocs-gen-files script: one API reference page per public module of jdem and calibration.

Walks the packages' sources (nothing is imported), writes `api/<package>/.../<module>.md` with a
mkdocstrings `::: module` directive (a package's `__init__.py` becomes the `index.md` of its
directory) and `api/SUMMARY.md`, the section's navigation for mkdocs-literate-nav. A new module
gets its page with no edit here; a module or package whose name starts with an underscore, and
`__main__`, get none.
"""

from __future__ import annotations

from pathlib import Path

import mkdocs_gen_files

PACKAGES = ("jdem", "calibration")

root = Path(__file__).resolve().parents[2]
nav = mkdocs_gen_files.Nav()

for package in PACKAGES:
    for source in sorted((root / package).rglob("*.py")):
        module_path = source.relative_to(root).with_suffix("")
        parts = module_path.parts
        if parts[-1] == "__init__":
            parts = parts[:-1]
            page = Path(*parts, "index.md")
        elif parts[-1] == "__main__":
            continue
        else:
            page = module_path.with_suffix(".md")
        if any(part.startswith("_") for part in parts):
            continue
        name = ".".join(parts)
        nav[parts] = page.as_posix()
        with mkdocs_gen_files.open(Path("api", page), "w") as out:
            out.write(f"::: {name}\n")
        mkdocs_gen_files.set_edit_path(Path("api", page), source.relative_to(root))

with mkdocs_gen_files.open("api/SUMMARY.md", "w") as summary:
    summary.writelines(nav.build_literate_nav())
