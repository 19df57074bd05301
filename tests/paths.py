"""Where the tests find the repository and their fixtures, whatever folder a test module sits in."""

from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FIXTURES = ROOT / "tests" / "fixtures"
TINY = FIXTURES / "tiny.toml"
TINY_DATA = FIXTURES / "tiny_data.toml"
PINNED = FIXTURES / "pinned.toml"
