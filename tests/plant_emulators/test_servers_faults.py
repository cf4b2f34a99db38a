import pytest

from plant_emulators.servers.faults import (
    Fault,
    FaultKind,
    FaultSet,
    FaultSpecError,
    parse_fault,
)

SIGNALS = ("y1", "y2", "h1")


@pytest.mark.parametrize(
    ("spec", "fault", "canonical"),
    [
        ("nan:y1", Fault(FaultKind.NAN, "y1"), "nan:y1"),
        (" FREEZE:y2 ", Fault(FaultKind.FREEZE, "y2"), "freeze:y2"),
        ("noise:y1:0.05", Fault(FaultKind.NOISE, "y1", 0.05), "noise:y1:0.05"),
        ("silence:5", Fault(FaultKind.SILENCE, None, 5.0), "silence:5"),
        ("silence", Fault(FaultKind.SILENCE), "silence"),
        ("exception:4", Fault(FaultKind.EXCEPTION, None, 4.0), "exception:4"),
        ("exception:11", Fault(FaultKind.EXCEPTION, None, 11.0), "exception:11"),
        ("delay:200", Fault(FaultKind.DELAY, None, 200.0), "delay:200"),
        ("drop", Fault(FaultKind.DROP), "drop"),
    ],
)
def test_parse(spec: str, fault: Fault, canonical: str) -> None:
    parsed = parse_fault(spec, SIGNALS)
    assert parsed == fault
    assert parsed.spec == canonical
    assert parse_fault(parsed.spec, SIGNALS) == parsed


@pytest.mark.parametrize(
    ("spec", "match"),
    [
        ("", "non-empty"),
        ("boom:y1", "unknown kind"),
        ("nan", "expected nan:SIGNAL"),
        ("nan:y9", "unknown signal 'y9'"),
        ("noise:y1", "expected noise:SIGNAL:STD"),
        ("noise:y1:-1", ">= 0"),
        ("noise:y1:abc", "must be a number"),
        ("silence:0", "> 0 s"),
        ("exception:9", "unknown Modbus exception code"),
        ("exception:4.5", "unknown Modbus exception code"),
        ("delay", "expected delay:MS"),
        ("delay:inf", "finite"),
        ("drop:1", "expected drop"),
    ],
)
def test_parse_errors(spec: str, match: str) -> None:
    with pytest.raises(FaultSpecError, match=match):
        parse_fault(spec, SIGNALS)


def test_fault_set_slots_clear_and_expiry() -> None:
    fs = FaultSet()
    assert fs.add(parse_fault("nan:y1"), now=0.0) is None
    # one sensor fault per signal: the last one wins
    assert fs.add(parse_fault("freeze:y1"), now=0.0) == parse_fault("nan:y1")
    fs.add(parse_fault("noise:y2:0.1"), now=0.0)
    fs.add(parse_fault("silence:2"), now=10.0)
    fs.add(parse_fault("delay:50"), now=10.0)
    fs.add(parse_fault("exception:6"), now=10.0)
    assert [f.spec for f in fs.faults()] == [
        "freeze:y1",
        "noise:y2:0.1",
        "silence:2",
        "delay:50",
        "exception:6",
    ]
    comm = fs.comm(now=11.0)
    assert comm.silent and comm.silence_remaining == pytest.approx(1.0)
    assert comm.exception_code == 6 and comm.delay == pytest.approx(0.05) and comm.any
    assert fs.expire(now=11.9) == []
    assert fs.expire(now=12.0) == [parse_fault("silence:2")]
    assert not fs.comm(now=12.0).silent
    assert fs.clear("y2") == [parse_fault("noise:y2:0.1")]
    assert fs.clear("delay") == [parse_fault("delay:50")]
    assert fs.clear("exception:6") == [parse_fault("exception:6")]
    assert fs.clear("nothing-matches") == []
    assert fs.clear("all") == [parse_fault("freeze:y1")]
    assert len(fs) == 0 and not fs.comm(now=13.0).any
    with pytest.raises(FaultSpecError, match="one-shot"):
        fs.add(parse_fault("drop"), now=0.0)
