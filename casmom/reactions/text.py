r"""The one-line-per-reaction text form of a network, as Catalyst.jl users write it.

Grammar (one reaction, or one reversible pair, per line; `#` starts a comment; blank lines
are skipped)::

    line      := side arrow side "," rate ["," rate]
    arrow     := "->"  (one rate)  |  "<->"  (two rates: forward, then backward)
    side      := "0" | term ("+" term)*
    term      := [count ["*"]] species        e.g. "A", "2 A", "2A", "2*A"
    rate      := parameter name | number      e.g. "k1", "0.05", "1e-3"

Species are identifiers, named in the order they first appear. A side may repeat a species
(`A + A` is `2 A`). Parsing gives plain data (`ParsedReaction`); the network is built by
[`ReactionNetwork.from_text`][casmom.reactions.network.ReactionNetwork.from_text].
"""

from __future__ import annotations

import re
from dataclasses import dataclass

__all__ = ["ParsedReaction", "formula", "parse_reactions"]

_TERM = re.compile(r"^(?:(?P<count>\d+)\s*\*?\s*)?(?P<species>[A-Za-z_][A-Za-z_0-9]*)$")
_NUMBER = re.compile(r"^[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?$")
_NAME = re.compile(r"^[A-Za-z_][A-Za-z_0-9]*$")
_FORM = "'<reactants> -> <products>, <rate>' or '<reactants> <-> <products>, <forward rate>, <backward rate>'"


@dataclass(frozen=True)
class ParsedReaction:
    """One irreversible reaction of a text line: where it came from, its sides and its rate
    (a parameter name or a float)."""

    line: int
    text: str
    reactants: dict[str, int]
    products: dict[str, int]
    rate: str | float
    direction: str  # "" (an irreversible line), "forward" or "backward" (a '<->' line)

    @property
    def name(self) -> str:
        """The reaction's label in messages: its formula and line, e.g. `'2 A -> B (line 1)'`."""
        return f"{formula(self.reactants, self.products)} (line {self.line})"


def formula(reactants, products) -> str:
    """A reaction written out in this grammar, e.g. `'2 A + B -> C'` (`0` for no species)."""

    def side(counts):
        return " + ".join(f"{c} {sp}" if c > 1 else sp for sp, c in counts.items()) or "0"

    return f"{side(reactants)} -> {side(products)}"


def parse_reactions(text: str) -> list[ParsedReaction]:
    """The reactions of `text` (see the module docstring), in order.

    Raises
    ------
    TypeError
        If `text` is not a string.
    ValueError
        Naming the line (its number and text) and what was expected there.
    """
    if not isinstance(text, str):
        raise TypeError(f"from_text needs the reactions as a string, one per line; got {type(text).__name__}")
    out: list[ParsedReaction] = []
    for number, raw in enumerate(text.splitlines(), start=1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue

        def fail(what: str, line=line, number=number) -> ValueError:
            return ValueError(f"from_text line {number} ({line!r}): {what}")

        reaction, _, rates_text = line.partition(",")
        if not _:
            raise fail(f"no rate: expected {_FORM} (a comma before each rate)")
        if "<->" in reaction:
            arrow, want = "<->", 2
        elif "->" in reaction:
            arrow, want = "->", 1
        else:
            raise fail(f"no arrow '->' or '<->': expected {_FORM}")
        lhs, rhs = reaction.split(arrow, 1)
        if "->" in rhs or "<-" in rhs:
            raise fail("more than one arrow; write one reaction (or one reversible pair) per line")
        rates = [r.strip() for r in rates_text.split(",")]
        if len(rates) != want or not all(rates):
            raise fail(f"'{arrow}' takes {want} rate{'s' if want > 1 else ''}, got {len(rates)} "
                       f"({rates_text.strip()!r}); expected {_FORM}")
        sides = [_side(s, fail) for s in (lhs, rhs)]
        values = [_rate(r, fail) for r in rates]
        if arrow == "->":
            out.append(ParsedReaction(number, line, sides[0], sides[1], values[0], ""))
        else:
            out.append(ParsedReaction(number, line, sides[0], sides[1], values[0], "forward"))
            out.append(ParsedReaction(number, line, sides[1], sides[0], values[1], "backward"))
    if not out:
        raise ValueError(f"from_text found no reactions in {text!r}; write one per line as {_FORM}")
    return out


def _side(text: str, fail) -> dict[str, int]:
    text = text.strip()
    if not text:  # '2 A -> , k1' is far more often a species left out than a wish for none
        raise fail("a side of the arrow is empty: write '0' (or \u2205) for no species")
    if text in ("0", "\u2205"):
        return {}
    counts: dict[str, int] = {}
    for term in text.split("+"):
        m = _TERM.match(term.strip())
        if not m:
            raise fail(f"cannot read the term {term.strip()!r}: expected a species name, optionally after a count "
                       f"('A', '2 A'), or '0' for no species")
        count = int(m["count"]) if m["count"] else 1
        if count == 0:
            raise fail(f"the term {term.strip()!r} has count 0; leave the species out, or write '0' for no species")
        counts[m["species"]] = counts.get(m["species"], 0) + count
    return counts


def _rate(text: str, fail) -> str | float:
    if _NAME.match(text):
        return text
    if _NUMBER.match(text):
        return float(text)
    raise fail(f"the rate {text!r} is neither a parameter name nor a number")
