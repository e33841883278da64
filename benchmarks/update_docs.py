"""Put the benchmark result tables into the docs (run by `make bench`).

Every block of a docs/*.md file between

    <!-- begin: benchmarks/results/NAME.md -->
    <!-- end: benchmarks/results/NAME.md -->

is replaced by that result file (with ``tail=N`` after the name: its last N
lines only), so the docs always show what the scripts last printed, stamp
included. Prose around the blocks is written by hand from those tables."""
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
BLOCK = re.compile(r"(<!-- begin: (\S+)(?: tail=(\d+))? -->\n)(.*?)(<!-- end: \2 -->)", re.S)


def fill(text: str) -> str:
    def repl(m):
        path = ROOT / m.group(2)
        if not path.exists():
            sys.exit(f"update_docs: {m.group(2)} does not exist (run its benchmark first)")
        lines = path.read_text().rstrip("\n").splitlines()
        if m.group(3):
            lines = lines[-int(m.group(3)):]
        return m.group(1) + "\n".join(lines) + "\n" + m.group(5)
    return BLOCK.sub(repl, text)


def main():
    for doc in sorted((ROOT / "docs").glob("*.md")):
        old = doc.read_text()
        new = fill(old)
        if new != old:
            doc.write_text(new)
            print(f"updated {doc.relative_to(ROOT)}")


if __name__ == "__main__":
    main()
