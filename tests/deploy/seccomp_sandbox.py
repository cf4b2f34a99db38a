"""Run a command under a seccomp filter that approximates a systemd unit's filters.

Usage: ``python seccomp_sandbox.py SPEC.json COMMAND [ARG...]``; SPEC holds

- ``allow``: system call names allowed (``SystemCallFilter=`` expanded; any other call
  fails with EPERM, as ``SystemCallErrorNumber=EPERM``);
- ``families``: address families ``socket()`` may use (``RestrictAddressFamilies=``;
  others fail with EAFNOSUPPORT, as systemd does);
- ``mdwe``: ``MemoryDenyWriteExecute=yes`` (no writable+executable ``mmap``, no
  ``mprotect`` adding PROT_EXEC).

Only libseccomp (ctypes) is used; no privilege is needed (``PR_SET_NO_NEW_PRIVS``). A test
helper: systemd itself is not running on the test machines.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import errno
import json
import os
import sys

SCMP_ACT_ALLOW = 0x7FFF0000
SCMP_CMP_EQ = 4
SCMP_CMP_MASKED_EQ = 7
PR_SET_NO_NEW_PRIVS = 38
PROT_WRITE, PROT_EXEC = 2, 4
AF_MAX = 46


def _errno(e: int) -> int:
    return 0x00050000 | (e & 0xFFFF)


class _Arg(ctypes.Structure):
    _fields_ = [
        ("arg", ctypes.c_uint),
        ("op", ctypes.c_int),
        ("datum_a", ctypes.c_uint64),
        ("datum_b", ctypes.c_uint64),
    ]


def main() -> None:
    with open(sys.argv[1]) as f:
        spec = json.load(f)
    name = ctypes.util.find_library("seccomp") or "libseccomp.so.2"
    lib = ctypes.CDLL(name, use_errno=True)
    lib.seccomp_init.restype = ctypes.c_void_p
    lib.seccomp_init.argtypes = [ctypes.c_uint32]
    lib.seccomp_syscall_resolve_name.argtypes = [ctypes.c_char_p]
    lib.seccomp_load.argtypes = [ctypes.c_void_p]
    add0 = lib.seccomp_rule_add
    add0.argtypes = [ctypes.c_void_p, ctypes.c_uint32, ctypes.c_int, ctypes.c_uint]
    add1 = ctypes.CDLL(name).seccomp_rule_add
    add1.argtypes = [ctypes.c_void_p, ctypes.c_uint32, ctypes.c_int, ctypes.c_uint, _Arg]

    ctx = ctypes.c_void_p(lib.seccomp_init(_errno(errno.EPERM)))
    special = {"socket", "mmap", "mprotect", "pkey_mprotect"} if spec["mdwe"] else {"socket"}
    for call in sorted(set(spec["allow"]) - special):
        nr = lib.seccomp_syscall_resolve_name(call.encode())
        if nr >= 0:
            assert add0(ctx, SCMP_ACT_ALLOW, nr, 0) == 0, call
    nr = lib.seccomp_syscall_resolve_name(b"socket")
    for family in range(AF_MAX):
        action = SCMP_ACT_ALLOW if family in spec["families"] else _errno(errno.EAFNOSUPPORT)
        assert add1(ctx, action, nr, 1, _Arg(0, SCMP_CMP_EQ, family, 0)) == 0
    if spec["mdwe"]:
        wx = PROT_WRITE | PROT_EXEC
        nr = lib.seccomp_syscall_resolve_name(b"mmap")
        for allowed in (0, PROT_WRITE, PROT_EXEC):  # never both
            assert add1(ctx, SCMP_ACT_ALLOW, nr, 1, _Arg(2, SCMP_CMP_MASKED_EQ, wx, allowed)) == 0
        for call in (b"mprotect", b"pkey_mprotect"):
            nr = lib.seccomp_syscall_resolve_name(call)
            if nr >= 0:
                rule = _Arg(2, SCMP_CMP_MASKED_EQ, PROT_EXEC, 0)
                assert add1(ctx, SCMP_ACT_ALLOW, nr, 1, rule) == 0
    assert ctypes.CDLL(None).prctl(PR_SET_NO_NEW_PRIVS, 1, 0, 0, 0) == 0
    assert lib.seccomp_load(ctx) == 0, "seccomp_load failed"
    os.execv(sys.argv[2], sys.argv[2:])


if __name__ == "__main__":
    main()
