"""Run the whole fault attack and print one table (the figures of the issue's closing note).

    ./run python tests/faults/attack.py                # Modbus and OPC UA
    ./run python tests/faults/attack.py --protocol modbus
    ./run python tests/faults/attack.py --markdown     # a table to paste

Columns, in cycles (one cycle = one period of the loop file): faulted cycles; survived
(the loop task ran to the stop request); bad-data commands (writes in faulted cycles that
differ from the previous command and the safe output; "n/a" where the gateway cannot
know, a stuck sensor); limit violations (range or rate); HOLD after (faulted cycles until
HOLD, "-" none); recovery (cycles after the fault until a good cycle); stray cancels
(asyncua/pymodbus cancellations translated by the adapter); tank overflow (the plant was
upset: a tank reached its rim; Modbus only); verdict (the assertions of the tests, with
the first that failed).
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import sys
import time

from fault_harness import (
    Outcome,
    TracingClock,
    check,
    modbus_scenarios,
    opcua_emulator,
    opcua_scenarios,
    run_modbus,
    run_opcua,
)

COLUMNS = (
    "class",
    "cycles",
    "survived",
    "bad-data cmds",
    "limit violations",
    "HOLD after",
    "recovery",
    "stray cancels",
    "tank overflow",
    "verdict",
)


def verdict(o: Outcome) -> str:
    """``pass`` or the first failed assertion of :func:`fault_harness.check`."""
    try:
        check(o)
    except AssertionError as exc:
        return "FAIL: " + str(exc).split("\n")[0].split(": ", 1)[-1]
    return "pass"


async def attack(protocol: str) -> list[tuple[str, Outcome]]:
    """Every scenario of ``protocol`` ("modbus", "opcua" or "both")."""
    out: list[tuple[str, Outcome]] = []
    if protocol in ("modbus", "both"):
        for s in modbus_scenarios(0.25):
            out.append(("Modbus", await run_modbus(s)))
    if protocol in ("opcua", "both"):
        clock = TracingClock()
        async with opcua_emulator(clock) as (emu, runner):
            for s in opcua_scenarios():
                out.append(("OPC UA", await run_opcua(s, emu, runner, clock)))
    return out


def render(results: list[tuple[str, Outcome]], markdown: bool) -> str:
    """The table as text."""
    rows = []
    for proto, o in results:
        r = o.row()
        rows.append([f"{proto}: {r['class']}", *(r[c] for c in COLUMNS[1:-1]), verdict(o)])
    if markdown:
        lines = ["| " + " | ".join(COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
        lines += ["| " + " | ".join(row) + " |" for row in rows]
        return "\n".join(lines)
    widths = [max(len(c), *(len(row[i]) for row in rows)) for i, c in enumerate(COLUMNS)]
    widths[-1] = len(COLUMNS[-1])
    fmt = "  ".join(f"{{:<{w}}}" for w in widths)
    return "\n".join([fmt.format(*COLUMNS), *(fmt.format(*row) for row in rows)])


def main(argv: list[str] | None = None) -> int:
    """Run the attack, print the table; exit 1 when any class failed."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--protocol", choices=("modbus", "opcua", "both"), default="both")
    parser.add_argument("--markdown", action="store_true")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.CRITICAL)  # the loop logs every fault: keep it quiet
    t0 = time.perf_counter()
    results = asyncio.run(attack(args.protocol))
    print(render(results, args.markdown))
    failed = [o for _, o in results if verdict(o) != "pass"]
    survived = sum(o.survived for _, o in results)
    bad = sum(o.bad_data_commands for _, o in results if o.scenario.detectable)
    print(
        f"\n{len(results)} fault classes tried, {survived} survived, {len(failed)} failed an "
        f"assertion; commands written from bad data: {bad}; "
        f"{time.perf_counter() - t0:.1f} s"
    )
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
