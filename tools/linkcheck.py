#!/usr/bin/env python3
"""Check every internal link of a built mdBook (standard library only).

Usage: linkcheck.py BOOK_DIR [MARKDOWN_SRC_DIR [PAGE.md ...]]

For each HTML page under BOOK_DIR: every relative href/src must name a file of the book, and every
#fragment must be an id on the page it points to. With MARKDOWN_SRC_DIR, also fails on a Markdown
link into a file outside the book (`../../src/x.rs`: mdBook copies no such file, so the link would be
dead on the published book). Each PAGE.md after it (README.md, ARCHITECTURE.md) must link only to files
that exist in the repository. Exits 1 listing every broken link. mdBook 0.5 has no maintained
link-check plugin (mdbook-linkcheck stops at 0.4), hence this script.
"""

import html.parser
import os
import re
import sys
import urllib.parse


class Page(html.parser.HTMLParser):
    def __init__(self):
        super().__init__()
        self.ids = set()
        self.links = []

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if "id" in a:
            self.ids.add(a["id"])
        if tag == "a" and "name" in a:
            self.ids.add(a["name"])
        for k in ("href", "src"):
            if a.get(k):
                self.links.append(a[k])


def parse(path):
    p = Page()
    with open(path, encoding="utf-8") as f:
        p.feed(f.read())
    return p


def check_book(book):
    pages = {}
    for dirpath, _, files in os.walk(book):
        for f in files:
            if f.endswith(".html"):
                full = os.path.join(dirpath, f)
                pages[os.path.normpath(full)] = parse(full)
    broken = []
    for page, p in sorted(pages.items()):
        if os.path.basename(page) in ("print.html", "toc.html", "404.html"):
            continue  # generated aggregates: every link there also stands on its own page
        for link in p.links:
            u = urllib.parse.urlsplit(link)
            if u.scheme or link.startswith("//") or link.startswith("mailto:"):
                continue
            target = page if not u.path else os.path.normpath(
                os.path.join(os.path.dirname(page), urllib.parse.unquote(u.path))
            )
            if not os.path.exists(target):
                broken.append(f"{os.path.relpath(page, book)}: {link}: no such file")
                continue
            if u.fragment and target.endswith(".html"):
                ids = pages[target].ids if target in pages else parse(target).ids
                if urllib.parse.unquote(u.fragment) not in ids:
                    broken.append(f"{os.path.relpath(page, book)}: {link}: no such anchor")
    return broken, len(pages)


LINK = re.compile(r"\]\(([^)\s]+)\)")


def local_links(path):
    """(link, its path) of every link in the Markdown file `path` outside code blocks that has no
    scheme and a path (anchors alone and URLs are left out)."""
    with open(path, encoding="utf-8") as fh:
        text = re.sub(r"```.*?```", "", fh.read(), flags=re.S)
    for link in LINK.findall(text):
        u = urllib.parse.urlsplit(link)
        if not u.scheme and u.path:
            yield link, u.path


def check_sources(src):
    broken = []
    root = os.path.abspath(src)
    for dirpath, _, files in os.walk(src):
        for f in files:
            if not f.endswith(".md"):
                continue
            full = os.path.join(dirpath, f)
            for link, path in local_links(full):
                target = os.path.abspath(os.path.join(dirpath, path))
                if not target.startswith(root + os.sep):
                    broken.append(f"{os.path.relpath(full, src)}: {link}: outside the book")
    return broken


def check_pages(pages):
    broken = []
    for page in pages:
        for link, path in local_links(page):
            if not os.path.exists(os.path.join(os.path.dirname(page), urllib.parse.unquote(path))):
                broken.append(f"{page}: {link}: no such file")
    return broken


def main():
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    broken, n = check_book(sys.argv[1])
    if len(sys.argv) >= 3:
        broken += check_sources(sys.argv[2])
    broken += check_pages(sys.argv[3:])
    for b in broken:
        print(f"linkcheck: {b}")
    if n == 0:
        print("linkcheck: no HTML pages found", file=sys.stderr)
        sys.exit(1)
    print(f"linkcheck: {n} pages, {len(broken)} broken links")
    sys.exit(1 if broken else 0)


if __name__ == "__main__":
    main()
