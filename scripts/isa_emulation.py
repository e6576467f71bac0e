#!/usr/bin/env python3
"""Run the kernel crate's AVX-512 and AVX512-BF16 code on a CPU that lacks them, in Bochs.

Why: the kernels dispatch at run time (AVX-512 / AVX2 + FMA / portable; for bf16, AMX /
AVX512-BF16 / f32 on bf16 values), and only the variant this CPU takes is exercised by the tests.
This script runs the cases of `tools/ljepa-isa-check` (a C ABI over the kernels) twice on the
same inputs:

1. natively, in a child process (whatever this CPU takes, plus each case's float64 reference);
2. inside the Bochs CPU emulator (the `bochscpu-python` wheel from PyPI) configured as a
   Sapphire Rapids: AVX-512 F/VL/DQ/BW and AVX512-BF16. Bochs as built there has no AMX; with
   `--amx` the guest has the tiles anyway, executed by this script (the "AMX" section below,
   scripts/amx_tiles.c), and the cases on the best bf16 kernel run on the AMX kernel. With
   `--baseline` it is a Sandy Bridge instead (AVX, neither AVX2 nor FMA nor AVX-512): the
   route of a CPU on which none of the kernels' SIMD variants runs — the `gemm` crate in its
   tiles of one shape, the portable element-wise kernels — for the cases that reach the
   kernels only through their run-time dispatch (the models, fine-tuning, batching).

and compares them with each case's contract (bit for bit, or within a stated tolerance, and
against the reference).

How the emulation runs code of this process: the guest's page tables map every readable page of
this process at its own address, backed by the process's own memory (Bochs reads and writes host
memory through `page_insert`), so the guest sees the library, its heap and its thread-local
storage exactly as they are. The guest runs as the single worker of a one-thread rayon pool (the
library starts it and calls back into this script on it): its FS base is that worker's, so
rayon's parallel loops find their worker and run inline. The guest's system calls (the
allocator's brk / mmap / mprotect, writes to stderr) stop the emulation, run here for real, and
the page tables follow the address space again. The library's own feature detection runs in the
guest (CPUID answers as the emulated CPU), which is why the native runs happen in another process:
std caches the answer in the library's memory, shared with the guest.

Two bugs of that Bochs are worked around (docs/kernels.md §9): the compressed displacement of
`vdpbf16ps` (probed, then rewritten in this process's copy of the library), and #UD on gathers
whose vector index is zmm16–31 (that instruction is executed here).

Usage: python scripts/isa_emulation.py [--lib target/release/libljepa_isa_check.so] [--json F]
       [--amx | --baseline] [--all] [--cases 0,3] [--no-workarounds] [--verbose] [--trace N]
Exit status 0 when every case meets its contract, 1 otherwise (2 for usage). Needs gcc (the
glibc shim below, the tile unit) and objdump (finding the displacements, CPUID and XGETBV).
"""

import argparse
import re
import ctypes
import functools
import hashlib
import importlib.metadata
import json
import os
import subprocess
import sys
import tempfile
import time

import numpy as np

PAGE = 4096
# The stub the guest returns to: `mov rdi, rax; mov eax, DONE; syscall; jmp $`.
DONE = 0x7FFF_FFFF
STUB = bytes([0x48, 0x89, 0xC7, 0xB8]) + DONE.to_bytes(4, "little") + bytes([0x0F, 0x05, 0xEB, 0xFE])
# Where SYSCALL lands (LSTAR): `jmp $`, so that whatever runs between the hook's stop and the
# emulator's return is a loop in place.
SPIN = bytes([0xEB, 0xFE])
# Bochs's CPU models, in the order of its cpudb (bochscpu's `cpu.model` parameter).
SAPPHIRE_RAPIDS = 30
SANDY_BRIDGE = 17  # corei7_sandy_bridge_2600k: AVX, no FMA, no AVX2 (--baseline)
# XCR0 the guest runs with: x87, SSE, AVX, and on the Sapphire Rapids the AVX-512 opmask /
# ZMM_Hi256 / Hi16_ZMM state
XCR0_AVX512, XCR0_AVX = 0xE7, 0x7
# glibc picks its string functions (memcpy, memset, strlen) once, natively, for this host's
# CPU; under --baseline the guest calls them too, so the process runs with the AVX2 / FMA / BMI2
# variants turned off (the SSE2 and AVX ones remain, which a Sandy Bridge has)
BASELINE_TUNABLES = "glibc.cpu.hwcaps=-AVX2,-AVX_Fast_Unaligned_Load,-FMA,-BMI2"
# x86-64 system calls the guest may make, forwarded to the host as they are.
SYS = {
    0: "read",
    1: "write",
    3: "close",
    5: "fstat",
    8: "lseek",
    9: "mmap",
    10: "mprotect",
    11: "munmap",
    12: "brk",
    17: "pread64",
    24: "sched_yield",
    25: "mremap",
    28: "madvise",
    39: "getpid",
    79: "getcwd",
    186: "gettid",
    202: "futex",
    204: "sched_getaffinity",
    217: "getdents64",
    228: "clock_gettime",
    257: "openat",
    262: "newfstatat",
    318: "getrandom",
    332: "statx",
}
# arch_prctl(ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA): answered here under --amx, not forwarded
ARCH_PRCTL, ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA = 158, 0x1023, 18
# ... those after which the address space must be read again (mprotect updates its own pages)
MEMORY_SYSCALLS = {9, 11, 12, 25}
MXCSR_FLUSHING = 0x1F80 | (1 << 15) | (1 << 6)  # masked exceptions + FTZ + DAZ, as ljepa's threads


def load_library(path):
    lib = ctypes.CDLL(path)
    lib.ljepa_isa_features.restype = ctypes.c_uint32
    lib.ljepa_isa_case_count.restype = ctypes.c_uint32
    lib.ljepa_isa_case_name.restype = ctypes.c_size_t
    lib.ljepa_isa_case_name.argtypes = [ctypes.c_uint32, ctypes.c_char_p, ctypes.c_size_t]
    lib.ljepa_isa_case_tolerance.restype = ctypes.c_double
    lib.ljepa_isa_case_tolerance.argtypes = [ctypes.c_uint32]
    lib.ljepa_isa_case_reference_tolerance.restype = ctypes.c_double
    lib.ljepa_isa_case_reference_tolerance.argtypes = [ctypes.c_uint32]
    lib.ljepa_isa_case_slow.restype = ctypes.c_int32
    lib.ljepa_isa_case_slow.argtypes = [ctypes.c_uint32]
    lib.ljepa_isa_case_bf16.restype = ctypes.c_int32
    lib.ljepa_isa_case_bf16.argtypes = [ctypes.c_uint32]
    lib.ljepa_isa_case_dispatched.restype = ctypes.c_int32
    lib.ljepa_isa_case_dispatched.argtypes = [ctypes.c_uint32]
    lib.ljepa_isa_case_run.restype = ctypes.c_int64
    lib.ljepa_isa_case_run.argtypes = [ctypes.c_uint32, ctypes.c_uint32, ctypes.c_void_p, ctypes.c_size_t]
    lib.ljepa_isa_park_worker.restype = ctypes.c_void_p
    lib.ljepa_isa_park_worker.argtypes = [ctypes.c_void_p]
    lib.ljepa_isa_release_worker.argtypes = [ctypes.c_void_p]
    return lib


def describe(features):
    names = ["avx2+fma", "avx512", "avx512-bf16", "amx-bf16"]
    have = [n for i, n in enumerate(names) if features >> i & 1]
    best = ["none", "f32-on-bf16-values", "avx512-bf16", "amx-bf16"][features >> 8 & 0xFF]
    return {"features": have, "bf16_kernel": best}


def cases(lib):
    out = []
    for i in range(lib.ljepa_isa_case_count()):
        buf = ctypes.create_string_buffer(256)
        n = lib.ljepa_isa_case_name(i, buf, 256)
        out.append(
            {
                "name": buf.raw[:n].decode(),
                "tolerance": lib.ljepa_isa_case_tolerance(i),
                "reference_tolerance": lib.ljepa_isa_case_reference_tolerance(i),
                "slow": lib.ljepa_isa_case_slow(i) == 1,
                "bf16": lib.ljepa_isa_case_bf16(i) == 1,
                "dispatched": lib.ljepa_isa_case_dispatched(i) == 1,
            }
        )
    return out


CAPACITY = 1 << 22


def native(lib_path, out_path):
    """The child: the selected cases and their references on this CPU, into an .npz."""
    lib = load_library(lib_path)
    arrays = {"features": np.array([lib.ljepa_isa_features()], dtype=np.uint32)}
    buf = np.empty(CAPACITY, dtype=np.float32)
    for i, case in enumerate(cases(lib)):
        if not selected(i, case):
            continue
        for ref in (0, 1) if case["reference_tolerance"] >= 0 else (0,):
            n = lib.ljepa_isa_case_run(i, ref, buf.ctypes.data, CAPACITY)
            if ref and n == -3:  # a reference of zeros, as many as the output
                arrays[f"ref{i}"] = np.zeros_like(arrays[f"out{i}"])
                continue
            if n < 0 or n > CAPACITY:
                raise SystemExit(f"native case {i} ({case['name']}): returned {n}")
            arrays[f"{'ref' if ref else 'out'}{i}"] = buf[:n].copy()
    tmp = out_path + ".part.npz"
    np.savez(tmp, **arrays)
    os.replace(tmp, out_path)


# set from the command line (main)
OPTIONS = {"verbose": False, "trace": 0, "cases": None, "workarounds": True, "all": False, "amx": False, "baseline": False}


def debug(msg):
    if OPTIONS["verbose"]:
        print(f"[isa_emulation {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def process_maps():
    """This process's mappings: (start, end, permissions, file offset, file or "anonymous")."""
    with open("/proc/self/maps") as f:
        for line in f:
            fields = line.split()
            lo, hi = (int(x, 16) for x in fields[0].split("-"))
            yield lo, hi, fields[1], int(fields[2], 16), fields[5] if len(fields) > 5 else "anonymous"


def where(addr):
    """The file and offset an address of this process maps (for messages)."""
    for lo, hi, _, offset, name in process_maps():
        if lo <= addr < hi:
            return f"{name}+{addr - lo + offset:#x}"
    return "unmapped"


class GuestFault(Exception):
    pass


class Guest:
    """One emulated x86-64 CPU in 64-bit user mode over this process's address space."""

    def __init__(self, bochscpu, fs_base):
        self.b = bochscpu
        self.mem = bochscpu.memory
        self.fs_base = fs_base
        self.libc = ctypes.CDLL(None, use_errno=True)
        self.libc.syscall.restype = ctypes.c_long
        self.libc.syscall.argtypes = [ctypes.c_long] * 7
        self.sess = bochscpu.Session()
        self.fault = None
        self.sess.missing_page_handler = self._missing_page
        self.next_gpa = 0x1_0000_0000
        self.tables = {}  # (level, va >> shift) -> host address of the table page
        self.mapped = {}  # page address -> (gpa, writable)
        self.pml4, self.pml4_gpa = self._table_page()
        # the return stub, SYSCALL's landing and the guest's stack: plain host memory, mapped
        # like the rest
        self.code = np.zeros(PAGE, dtype=np.uint8)
        self.code[: len(STUB)] = np.frombuffer(STUB, dtype=np.uint8)
        self.code[64 : 64 + len(SPIN)] = np.frombuffer(SPIN, dtype=np.uint8)
        self.stack = np.zeros(8 << 20, dtype=np.uint8)
        self.syscalls = {}
        self.emulated_gathers = 0
        self.emulate_gathers = True
        self.tiles = None  # a TileUnit when the guest has AMX (--amx)
        self.sync()
        self.hook = bochscpu.Hook()
        self.hook.far_branch = self._far_branch
        self.hook.exception = self._exception
        self.recent = None
        if OPTIONS["trace"]:
            # the last instructions before a stop, for debugging this harness (slow)
            import collections

            self.recent = collections.deque(maxlen=OPTIONS["trace"])
            self.hook.before_execution = lambda sess, cpu, insn: self.recent.append(sess.cpu.state.rip)
        self.stop = None

    # -- memory ---------------------------------------------------------------------------

    def _missing_page(self, gpa):
        # every gpa the tables name is inserted; a miss is a bug here, not in the guest
        self.fault = f"Bochs asked for unmapped guest-physical page {gpa:#x}"
        self.mem.page_insert(gpa, self.mem.allocate_host_page())
        self.sess.stop()

    def _gpa(self):
        g = self.next_gpa
        self.next_gpa += PAGE
        return g

    def _table_page(self):
        hva = self.mem.allocate_host_page()
        ctypes.memset(hva, 0, PAGE)
        gpa = self._gpa()
        self.mem.page_insert(gpa, hva)
        return hva, gpa

    def _entry(self, va):
        """The address of the page-table entry for `va`, making the tables on the way."""
        table = self.pml4
        for level, shift in ((4, 39), (3, 30), (2, 21)):
            slot = table + ((va >> shift) & 511) * 8
            key = (level, va >> shift)
            if key not in self.tables:
                hva, gpa = self._table_page()
                self.tables[key] = hva
                ctypes.c_uint64.from_address(slot).value = gpa | 0b111  # present, writable, user
            table = self.tables[key]
        return table + ((va >> 12) & 511) * 8

    def _map(self, va, writable):
        """The host page at `va` at its own address in the guest (user, read, write if asked)."""
        have = self.mapped.get(va)
        if have is not None and have[1] == writable:
            return
        gpa = have[0] if have else self._gpa()
        if not have:
            self.mem.page_insert(gpa, va)
        self.mapped[va] = (gpa, writable)
        ctypes.c_uint64.from_address(self._entry(va)).value = gpa | 0b101 | (writable << 1)

    def _unmap(self, va):
        have = self.mapped.pop(va, None)
        if have is not None:
            ctypes.c_uint64.from_address(self._entry(va)).value = 0
            self.mem.page_remove(have[0])

    def sync(self):
        """Map every readable page of this process at its own address (writable where it is)."""
        want = {}
        for lo, hi, perms, _, _ in process_maps():
            if perms[0] != "r" or hi > 1 << 47:  # unreadable, or [vsyscall]
                continue
            for va in range(lo, hi, PAGE):
                want[va] = perms[1] == "w"
        for va in [v for v in self.mapped if v not in want]:
            self._unmap(va)
        for va, writable in want.items():
            self._map(va, writable)

    def set_pages(self, pages, prot):
        """Pages whose protection is now `prot` (PROT_READ 1, PROT_WRITE 2): mapped when
        readable, writable when writable, unmapped otherwise."""
        for va in pages:
            if prot & 1:
                self._map(va, bool(prot & 2))
            else:
                self._unmap(va)

    # -- hooks ------------------------------------------------------------------------------

    def _far_branch(self, sess, cpu, what, prev_cs, prev_rip, new_cs, new_rip):
        self.stop = "syscall"
        sess.stop()

    def _exception(self, sess, cpu, vector, error_code):
        self.stop = f"exception {vector} (error code {error_code:#x})"
        sess.stop()

    # -- running ------------------------------------------------------------------------------

    def _segment(self, selector, attr, base=0):
        s = self.b.Segment()
        s.present, s.selector, s.base, s.limit, s.attr = True, selector, base, 0xFFFF_FFFF, attr
        return s

    def _user_state(self, st):
        st.cs = self._segment(0x33, 0x22FB)  # 64-bit code, DPL 3
        data = self._segment(0x2B, 0xCF3)
        st.ss = st.ds = st.es = st.gs = data
        st.fs = self._segment(0x2B, 0xCF3, self.fs_base)
        return st

    def call(self, fn, *args, stack_top=None):
        """Calls the C function at `fn` with up to six integer arguments; returns rax. The
        stack starts at the top of the guest's own unless `stack_top` says where (a call made
        while another is stopped: below that one's frames)."""
        st = self.b.State()
        self.b.cpu.set_long_mode(st)
        cr4 = self.b.cpu.ControlRegister(st.cr4)
        cr4.OSFXSR = cr4.OSXMMEXCPT = cr4.OSXSAVE = True
        st.cr4 = int(cr4)
        st.xcr0 = XCR0_AVX if OPTIONS["baseline"] else XCR0_AVX512
        st.cr3 = self.pml4_gpa
        st.mxcsr = MXCSR_FLUSHING
        st.fpcw = 0x37F
        st.star = (0x10 << 32) | (0x23 << 48)
        st.lstar = self.code.ctypes.data + 64
        st.sfmask = 0
        st.rflags = 0x202
        top = (stack_top or self.stack.ctypes.data + len(self.stack) - 64) & ~0xF
        ctypes.c_uint64.from_address(top - 8).value = self.code.ctypes.data
        st.rsp = top - 8  # as after a `call`: rsp + 8 is 16-byte aligned
        st.rip = fn
        for reg, value in zip(("rdi", "rsi", "rdx", "rcx", "r8", "r9"), args):
            setattr(st, reg, value)
        self.sess.cpu.state = self._user_state(st)
        while True:
            self.stop = None
            self.sess.run([self.hook])
            st = self.sess.cpu.state
            if self.fault:
                raise GuestFault(self.fault)
            if self.stop == "exception 6 (error code 0x0)":
                if self.tiles is not None and self.tiles.step(st):
                    continue
                if self.emulate_gathers and self._gather_with_high_index(st):
                    continue
            if self.stop != "syscall":
                if self.recent:
                    debug("last instructions: " + ", ".join(where(r) for r in self.recent))
                detail = ""
                if self.stop.startswith("exception 14"):  # a page fault: where, and what the tables say
                    page = st.cr2 & ~(PAGE - 1)
                    detail = f"; address {st.cr2:#x} ({where(st.cr2)}), page {'mapped' if page in self.mapped else 'not mapped'}"
                raise GuestFault(f"guest stopped at rip {st.rip:#x} ({where(st.rip)}): {self.stop}{detail}")
            nr = st.rax
            if nr == DONE:
                return st.rdi
            st.rax = self.syscall(nr, st.rdi, st.rsi, st.rdx, st.r10, st.r8, st.r9) & (2**64 - 1)
            st.rip, st.rflags = st.rcx, st.r11
            self.sess.cpu.state = self._user_state(st)

    def _stack_hint(self):
        """Prints the code addresses on the guest's stack (file + offset: give them to
        `addr2line` after adding the segment's address), the likely callers of a fault."""
        rsp, seen = self.sess.cpu.state.rsp, []
        for i in range(4096):
            if (rsp + 8 * i) & ~(PAGE - 1) not in self.mapped:
                break
            value = ctypes.c_uint64.from_address(rsp + 8 * i).value
            page = self.mapped.get(value & ~(PAGE - 1))
            if page is not None and not page[1]:  # read-only pages: code (and constants)
                w = where(value)
                if w not in seen:
                    seen.append(w)
            if len(seen) >= 16:
                break
        debug("code addresses on the guest stack: " + ", ".join(seen))

    GPRS = ("rax", "rcx", "rdx", "rbx", "rsp", "rbp", "rsi", "rdi") + tuple(f"r{i}" for i in range(8, 16))

    def _gather_with_high_index(self, st):
        """Bochs raises #UD on an EVEX gather whose vector index is zmm16–31 (EVEX.V' clear),
        which the instruction set defines and the CPUs run. This runs the one form the kernels' compiled
        code has, `vgatherqps xmm/ymm{k1}, [base + vindex*scale (+ disp)]` shortly after
        `kxnorb` or `kxnorw k1, k0, k0` (all lanes), and steps over it; anything else stays a fault. (When
        the hook stops the CPU, its rip may already point past the faulting instruction: the
        gather is looked for at rip and ending at rip.)"""
        for start in (st.rip, st.rip - 7, st.rip - 8, st.rip - 11):
            gather = self._decode_gather(start)
            if gather and (start == st.rip or start + gather["length"] == st.rip):
                break
        else:
            return False
        zmm = st.zmm
        addr = getattr(st, self.GPRS[gather["base"]]) + gather["disp"]
        idx = [q - 2**64 if q >= 2**63 else q for q in zmm[gather["index"]].q[: gather["lanes"]]]
        vals = [ctypes.c_uint32.from_address(addr + i * gather["scale"]).value for i in idx]
        words = vals + [0] * (16 - gather["lanes"])  # EVEX zeroes the destination above its width
        z = zmm[gather["dst"]]
        z.q = [words[2 * j] | words[2 * j + 1] << 32 for j in range(8)]
        zmm[gather["dst"]] = z
        st.zmm = zmm
        st.rip = start + gather["length"]
        self.sess.cpu.state = self._user_state(st)
        self.emulated_gathers += 1
        return True

    @staticmethod
    def _decode_gather(at):
        code = ctypes.string_at(at, 11)
        before = ctypes.string_at(at - 16, 16)
        p0, p1, p2, op, modrm = code[1], code[2], code[3], code[4], code[5]
        if not (
            code[0] == 0x62 and p0 & 3 == 2 and p1 & 0x83 == 0x01 and op == 0x93 and p2 & 7 == 1
            and not p2 & 0x80 and modrm & 7 == 4 and not p2 & 0x08
            and (bytes([0xC5, 0xFD, 0x46, 0xC8]) in before or bytes([0xC5, 0xFC, 0x46, 0xC8]) in before)
        ):
            return None
        sib, mod = code[6], modrm >> 6
        lanes = {2: 8, 1: 4}.get(p2 >> 5 & 3)
        if lanes is None or mod == 3:
            return None
        # the SIB's base, scale and displacement as any memory operand's (EVEX.B̄ extends the
        # base); its index is a vector register, put together below
        base, _, scale, disp, n, _ = memory_operand(code, 5, 0, 0 if p0 & 0x20 else 1)
        if base is None:
            return None
        if mod == 1:
            disp *= 4  # disp8 × N, N = 4 (one dword)
        return {
            "index": (sib >> 3 & 7) | (0 if p0 & 0x40 else 8) | 16,
            "base": base,
            "dst": (modrm >> 3 & 7) | (0 if p0 & 0x80 else 8) | (0 if p0 & 0x10 else 16),
            "scale": scale,
            "lanes": lanes,
            "disp": disp,
            "length": 5 + n,
        }

    def syscall(self, nr, *args):
        if nr == ARCH_PRCTL and self.tiles is not None and args[:2] == (ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA):
            # the kernels ask Linux for the tile data once; the emulated CPU's "kernel" grants it
            key = "arch_prctl (tile data; answered here)"
            self.syscalls[key] = self.syscalls.get(key, 0) + 1
            return 0
        name = SYS.get(nr)
        if name is None:
            if OPTIONS["verbose"]:
                self._stack_hint()
            raise GuestFault(f"the guest made system call {nr}, which this harness does not forward")
        if name == "futex" and args[1] & 0x7F not in (1, 129):  # only FUTEX_WAKE (private or not)
            raise GuestFault("the guest waits on a futex: nothing would wake it")
        if name == "write" and args[0] not in (1, 2):
            raise GuestFault(f"the guest writes to fd {args[0]}")
        if name == "openat" and args[2] & 3 != 0:  # O_RDONLY only: the cases read fixtures
            raise GuestFault(f"the guest opens {ctypes.string_at(args[1]).decode(errors='replace')} for writing")
        self.syscalls[name] = self.syscalls.get(name, 0) + 1
        ret = self.libc.syscall(nr, *[ctypes.c_long(a if a < 2**63 else a - 2**64) for a in args], 0)
        if ret == -1:
            ret = -ctypes.get_errno()
        if nr == 10 and ret == 0:
            # mprotect: exactly these pages change (the allocator growing an arena), so they
            # alone are updated instead of reading the whole address space again
            lo, length, prot = args[0], args[1], args[2]
            self.set_pages(range(lo & ~(PAGE - 1), lo + length, PAGE), prot)
        elif nr in MEMORY_SYSCALLS:
            self.sync()
        return ret


# Probes of Bochs's displacement scale (disp8·N) for the two bf16 instructions whose memory form
# the kernels' compiled code uses: each reads [rsi + 1·N] and reports which dword it got.
# vmovups zmm4, [rdi]; vpxorq zmm0, zmm0, zmm0; vdpbf16ps zmm0, zmm4, [rsi + 1·N];
# vmovups [rdx], zmm0; vzeroupper; ret
DPBF16_PROBE = bytes.fromhex("62f17c48102762f1fd48efc062f25e4852460162f17c481102c5f877c3")
# vcvtneps2bf16 ymm0, [rsi + 1·N]; vmovups [rdx], ymm0; vzeroupper; ret
CVTNEPS2BF16_PROBE = bytes.fromhex("62f27e48724601c5fc1102c5f877c3")
# The defined N for both, 512-bit and not broadcast (tuple type Full): 64 bytes.
FULL_N = 64


# Every page fresh_code made, kept for the life of the process: were one freed, the allocator
# could hand its memory to the next one, whose code Bochs would then run as the old one's
# (its cache of decoded instructions is keyed by the physical page, which the page tables keep).
# Seen: the XGETBV probe ran as the displacement probe, on a heap layout that reused its page.
CODE_PAGES = []


def fresh_code(code):
    """`code` on a page of its own that no guest has run before (Bochs caches decoded
    instructions by physical page and does not see the host rewrite one)."""
    page = np.zeros(3 * PAGE, dtype=np.uint8)
    CODE_PAGES.append(page)
    addr = (page.ctypes.data + PAGE - 1) & ~(PAGE - 1)
    ctypes.memmove(addr, code, len(code))
    return addr


def bochs_disp8_scales(guest):
    """{mnemonic: N} as this Bochs decodes vdpbf16ps and vcvtneps2bf16 memory operands."""
    bf16 = lambda v: (np.asarray(v, np.float32).view(np.uint32) >> 16).astype(np.uint16)  # noqa: E731
    # vdpbf16ps: lane i gets x.bf16[2i]·m.bf16[2i] (+ the odd pair, zero here); x's even halves
    # are 1, and dword j of m holds j in its even half
    x = np.zeros(32, np.uint16)
    x[0::2] = bf16(np.ones(16))
    m = np.zeros(1024, np.uint16)
    m[0::2] = bf16(np.arange(512))
    out = np.zeros(16, np.float32)
    code = fresh_code(DPBF16_PROBE)
    guest.sync()  # the new pages
    guest.call(code, x.ctypes.data, m.ctypes.data, out.ctypes.data)
    dp = int(out[0]) * 4
    # vcvtneps2bf16: lane 0 is the rounded f32 at [rsi + N]; dword j holds j
    f = np.arange(512, dtype=np.float32)
    half = np.zeros(16, np.uint16)
    code = fresh_code(CVTNEPS2BF16_PROBE)
    guest.sync()
    guest.call(code, 0, f.ctypes.data, half.ctypes.data)
    cvt = int((half[:1].astype(np.uint32) << 16).view(np.float32)[0]) * 4
    return {"vdpbf16ps": dp, "vcvtneps2bf16": cvt}


@functools.lru_cache(maxsize=None)
def library_code(lib_path):
    """(where the library is mapped in this process, its `objdump -d` listing as lines); read
    once per process (2.5 s of objdump), for the displacement patch and the CPUID rewrite alike."""
    real = os.path.realpath(lib_path)
    base = next((lo for lo, _, _, offset, name in process_maps() if offset == 0 and os.path.realpath(name) == real), None)
    if base is None:
        raise GuestFault(f"{lib_path} is not mapped in this process")
    try:
        listing = subprocess.run(["objdump", "-d", "-w", lib_path], check=True, capture_output=True, text=True).stdout
    except (OSError, subprocess.CalledProcessError) as e:
        raise GuestFault(f"objdump could not list {lib_path}: {e}")
    return base, listing.splitlines()


def listed_instructions(listing, mnemonics):
    """(offset, raw bytes, mnemonic) of each instruction of the listing with one of `mnemonics`."""
    for line in listing:
        parts = line.split("\t")
        if len(parts) < 3 or parts[2].split(" ")[0] not in mnemonics:
            continue
        yield int(parts[0].strip().rstrip(":"), 16), bytes.fromhex(parts[1].replace(" ", "")), parts[2].split(" ")[0]


def write_code(addr, data):
    """Writes `data` over this process's (private) copy of code at `addr`."""
    libc = ctypes.CDLL(None, use_errno=True)
    libc.mprotect.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int]
    page = addr & ~(PAGE - 1)
    if libc.mprotect(page, 2 * PAGE, 7) != 0:
        raise GuestFault(f"mprotect of the library's code failed (errno {ctypes.get_errno()})")
    ctypes.memmove(addr, data, len(data))
    libc.mprotect(page, 2 * PAGE, 5)


def patch_disp8(lib_path, scales):
    """Rewrites, in this process's copy of the library's code, each compressed displacement
    (disp8·N) of the instructions whose N Bochs gets wrong, so that Bochs's N gives the address
    the defined N gives: disp8' = disp8 · 64 / N_bochs. Returns the number patched; raises where a
    displacement cannot be expressed. Only this process's mapping changes (a private copy), and
    this process never runs that code natively (the native runs are another process)."""
    wrong = {k: v for k, v in scales.items() if v != FULL_N}
    if not wrong:
        return 0
    if any(v <= 0 or FULL_N % v for v in wrong.values()):
        raise GuestFault(f"Bochs's displacement scales {wrong} are not divisors of 64")
    base, listing = library_code(lib_path)
    patched = 0
    for offset, raw, mnemonic in listed_instructions(listing, wrong):
        modrm = raw[5]
        if raw[0] != 0x62 or modrm >> 6 != 1 or raw[3] & 0x10:  # not EVEX disp8, or broadcast
            continue
        at = 7 if modrm & 7 == 4 else 6
        new = ctypes.c_int8(raw[at]).value * FULL_N // wrong[mnemonic]
        if not -128 <= new <= 127:
            raise GuestFault(f"{mnemonic} at {offset:#x} has a displacement Bochs cannot be given")
        write_code(base + offset + at, new.to_bytes(1, "little", signed=True))
        patched += 1
    return patched


# -- AMX (--amx) -------------------------------------------------------------------------------
#
# This Bochs has no AMX: its CPUID says so and each tile instruction raises #UD. Under --amx the
# guest gets the tiles anyway: CPUID leaf 7 reports AMX-TILE and AMX-BF16 (and leaves 0xD, 0x1D,
# 0x1E the tile state and palette), XGETBV reports the tile state enabled in XCR0, the kernels'
# arch_prctl for the tile data is granted, and each tile instruction is executed by TileUnit
# (scripts/amx_tiles.c holds the tile registers and the arithmetic). CPUID and XGETBV cannot be
# hooked in Bochs, so the library's copies of them in this process are rewritten to UD2 and
# answered by running the real instruction in the guest, then adding the AMX bits.

UD2 = b"\x0f\x0b"
# (probe code: rdi = leaf / register, rsi = subleaf, rdx = out) -> out[0..4] = eax, ebx, ecx, edx
# mov r10, rdx; mov eax, edi; mov ecx, esi; push rbx; cpuid; mov [r10], eax; mov [r10+4], ebx;
# mov [r10+8], ecx; mov [r10+12], edx; pop rbx; ret
CPUID_PROBE = bytes.fromhex("4989d2" "89f8" "89f1" "53" "0fa2" "418902" "41895a04" "41894a08" "4189520c" "5b" "c3")
# mov r10, rdx; mov ecx, edi; xgetbv; mov [r10], eax; mov [r10+4], edx; ret
XGETBV_PROBE = bytes.fromhex("4989d2" "89f9" "0f01d0" "418902" "41895204" "c3")
XTILE_STATE = 0b11 << 17  # XCR0 bits 17 (XTILECFG) and 18 (XTILEDATA)


def patch_feature_queries(lib_path):
    """Rewrites every CPUID and XGETBV of this process's copy of the library to UD2 (XGETBV's
    third byte a NOP); returns {address: (mnemonic, length)}."""
    base, listing = library_code(lib_path)
    queries = {}
    for offset, raw, mnemonic in listed_instructions(listing, ("cpuid", "xgetbv")):
        if raw not in (b"\x0f\xa2", b"\x0f\x01\xd0"):
            raise GuestFault(f"{mnemonic} at {offset:#x} is encoded as {raw.hex()}, not as expected")
        write_code(base + offset, UD2 + b"\x90" * (len(raw) - 2))
        queries[base + offset] = (mnemonic, len(raw))
    return queries


TILE_SOURCE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "amx_tiles.c")

# Slips in amx_tiles.c that the tile unit's self check must catch, each (what, text, its
# replacement); the text must occur once in the source (else this list is out of date).
TILE_SLIPS = [
    ("the odd sum not flushed", "acc[n] = flush(s + a1 * from_bf16(brow[2 * n + 1]));", "acc[n] = s + a1 * from_bf16(brow[2 * n + 1]);"),
    ("the even sum not flushed", "float s = flush(acc[n] + a0 * from_bf16(brow[2 * n]));", "float s = acc[n] + a0 * from_bf16(brow[2 * n]);"),
    (
        "the odd product before the even one",
        "float s = flush(acc[n] + a0 * from_bf16(brow[2 * n]));\n                acc[n] = flush(s + a1 * from_bf16(brow[2 * n + 1]));",
        "float s = flush(acc[n] + a1 * from_bf16(brow[2 * n + 1]));\n                acc[n] = flush(s + a0 * from_bf16(brow[2 * n]));",
    ),
    ("subnormal inputs read as they are", "    if ((bits & 0x7F800000u) == 0)\n        bits &= 0x80000000u;\n", ""),
    ("a register allowed twice", "|| d == a || d == b || a == b)", ")"),
    ("a configuration that keeps the tiles", "    memset(&unit, 0, sizeof unit);\n    memcpy(unit.config, m, 64);", "    memcpy(unit.config, m, 64);"),
    ("a reserved byte accepted", "            return GP; /* reserved bytes */", "            ; /* reserved bytes */"),
    ("rows without bytes accepted", "|| (r == 0) != (c == 0))", ")"),
    ("whole rows stored", "unit.data[t][r], unit.colsb[t]);\n    unit.start_row = 0;\n    return 0;\n}\n\n/* bf16", "unit.data[t][r], 64);\n    unit.start_row = 0;\n    return 0;\n}\n\n/* bf16"),
]


def tile_library(workdir, source=None, name="amx_tiles"):
    """scripts/amx_tiles.c (or `source`, a variant of it), built into `workdir` as `name`.so."""
    src = TILE_SOURCE
    if source is not None:
        src = os.path.join(workdir, name + ".c")
        with open(src, "w") as f:
            f.write(source)
    so = os.path.join(workdir, name + ".so")
    subprocess.run(["gcc", "-shared", "-fPIC", "-O2", "-ffp-contract=off", "-o", so, src], check=True)
    lib = ctypes.CDLL(so)
    lib.amx_tilerelease.argtypes = []
    for name in ("amx_ldtilecfg", "amx_sttilecfg"):
        getattr(lib, name).argtypes = [ctypes.c_void_p]
    for name in ("amx_geometry", "amx_tilezero"):
        getattr(lib, name).argtypes = [ctypes.c_int]
    for name in ("amx_tileloadd", "amx_tilestored"):
        getattr(lib, name).argtypes = [ctypes.c_int, ctypes.c_uint64, ctypes.c_int64]
    lib.amx_tdpbf16ps.argtypes = [ctypes.c_int] * 3
    return lib


def tile_self_check(lib):
    """amx_tiles.c against a numpy statement of the same semantics, and its faults, before any
    case runs: TDPBF16PS on tiles of odd shapes (13 rows, 10 k pairs, 12 columns) must give the
    same bits as the manual's loop written here — among its outputs two whose sums turn
    subnormal, after an even and after an odd product (flushed: FTZ), and one whose only product
    has a subnormal factor (read as zero: DAZ); stores
    must honour the stride and touch only the configured bytes; a configuration must zero the
    tiles; an invalid one must raise #GP, and unchainable or repeated operands #UD. Returns what
    failed (empty: all held)."""
    failed = []
    rng = np.random.default_rng(7)
    tiny = np.float32(1.17549435e-38)

    def bf16(x):
        return (np.asarray(x, np.float32).view(np.uint32) >> 16).astype(np.uint16)

    def f32_of(h):
        bits = h.astype(np.uint32) << 16
        bits = np.where(bits & 0x7F800000 == 0, bits & 0x80000000, bits)  # DAZ
        return bits.view(np.float32)

    def flush(x):
        return np.where(np.abs(x) < tiny, np.copysign(np.float32(0), x), x).astype(np.float32)

    m, pairs, n = 13, 10, 12
    a = bf16(rng.standard_normal((m, 2 * pairs)))
    b = bf16(rng.standard_normal((pairs, 2 * n)))
    c = (rng.standard_normal((m, n)) * 4).astype(np.float32)
    # in the last k pair (an earlier subnormal would be flushed by the next add anyway):
    # row 3, column 5: 0 + 2^-120 − 2^-120·(1 − 2^-8) = 2^-128 after the odd product (FTZ: 0);
    # row 5, column 8: 2^-120 − 2^-120·(1 − 2^-8) after the even one, then + 2^-126 (FTZ: 2^-126,
    # else 1.25·2^-126)
    top = 2 * pairs - 2
    a[3], c[3], a[5], c[5] = 0, 0, 0, 0
    a[3, top:] = bf16([2.0**-60, -(2.0**-60)])
    b[pairs - 1, 10:12] = bf16([2.0**-60, 2.0**-60 * (1 - 2.0**-8)])
    c[5, 8] = 2.0**-120
    a[5, top:] = bf16([-(2.0**-60), 2.0**-63])
    b[pairs - 1, 16:18] = bf16([2.0**-60 * (1 - 2.0**-8), 2.0**-63])
    # row 4, column 7: the subnormal 2^-127 times 2^100 (DAZ: 0, else 2^-27)
    a[4], c[4] = 0, 0
    a[4, 0] = 0x0040
    b[0, 14] = bf16(2.0**100)
    want = flush(c)
    for k in range(pairs):
        for half in (0, 1):
            want = flush(want + f32_of(a[:, 2 * k + half])[:, None] * f32_of(b[k, half::2])[None, :])
    if want[3, 5] != 0 or want[4, 7] != 0 or want[5, 8] != np.float32(2.0**-126):
        failed.append("the self check's subnormal cases are not where it means them")
    cfg = np.zeros(64, np.uint8)
    cfg[0] = 1
    for t, (rows, colsb) in enumerate([(m, 4 * n), (m, 4 * pairs), (pairs, 4 * n)]):
        cfg[16 + 2 * t], cfg[48 + t] = colsb, rows
    stride = 96  # bytes between rows in memory, more than any row
    mem = np.full((3, 16, stride), 0xAB, np.uint8)
    for t, x in enumerate((c.view(np.uint8), a.view(np.uint8), b.view(np.uint8))):
        mem[t, : x.shape[0], : x.shape[1]] = x
    out = np.full((16, stride), 0xCD, np.uint8)
    rc = [lib.amx_ldtilecfg(cfg.ctypes.data)]
    rc += [lib.amx_tileloadd(t, mem[t].ctypes.data, stride) for t in range(3)]
    rc += [lib.amx_tdpbf16ps(0, 1, 2), lib.amx_tilestored(0, out.ctypes.data, stride)]
    got = out[:m, : 4 * n].copy().view(np.float32)
    differ = int(np.sum(got.view(np.uint32) != want.view(np.uint32)))
    if any(rc) or differ:
        failed.append(f"tdpbf16ps: return codes {rc}, {differ} of {want.size} values differ from the manual's loop")
    if (out[:m, 4 * n :] != 0xCD).any() or (out[m:] != 0xCD).any():
        failed.append("tilestored wrote past the configured rows or bytes")
    # a configuration zeroes the tiles: tile 3 (16 x 64) loaded, configured again, stored
    square = np.zeros(64, np.uint8)
    square[0] = 1
    square[16:32:2], square[48:56] = 64, 16  # all 8 tiles 16 rows x 64 bytes
    full = np.full((16, 64), 0xEE, np.uint8)
    lib.amx_ldtilecfg(square.ctypes.data)
    lib.amx_tileloadd(3, full.ctypes.data, 64)
    lib.amx_ldtilecfg(square.ctypes.data)
    lib.amx_tilestored(3, full.ctypes.data, 64)
    if (full != 0).any():
        failed.append("a tile is not zero after a new configuration")
    checks = [
        ("tdpbf16ps with dst = src1", lib.amx_tdpbf16ps(0, 0, 2), 6),
        ("tdpbf16ps with src1 = src2", lib.amx_tdpbf16ps(0, 1, 1), 6),
    ]
    lib.amx_ldtilecfg(cfg.ctypes.data)
    checks += [
        ("tdpbf16ps whose src2 rows differ from src1's k pairs", lib.amx_tdpbf16ps(0, 2, 1), 6),
        ("tileloadd of an unconfigured tile", lib.amx_tileloadd(5, mem[0].ctypes.data, stride), 6),
    ]
    for what, byte, value in (("palette 2", 0, 2), ("a reserved byte", 5, 1), ("17 rows", 48, 17), ("a tile beyond 8", 48 + 8, 1), ("rows without bytes", 48 + 6, 1)):
        bad = cfg.copy()
        bad[byte] = value
        checks.append((f"ldtilecfg with {what}", lib.amx_ldtilecfg(bad.ctypes.data), 13))
    lib.amx_tilerelease()
    checks.append(("tilezero after tilerelease", lib.amx_tilezero(0), 6))
    failed += [f"{what}: returned {got}, expected {want}" for what, got, want in checks if got != want]
    return failed


def tile_slips_missed(workdir):
    """Each of TILE_SLIPS built into its own library and put through tile_self_check; returns
    what went wrong (a slip the check let through, or a slip no longer in the source)."""
    with open(TILE_SOURCE) as f:
        source = f.read()
    missed = []
    for i, (what, text, replacement) in enumerate(TILE_SLIPS):
        if source.count(text) != 1:
            missed.append(f"slip {what!r}: its text is not in amx_tiles.c once (the list is out of date)")
            continue
        if not tile_self_check(tile_library(workdir, source.replace(text, replacement), f"amx_tiles_slip{i}")):
            missed.append(f"slip {what!r} passes the self check")
    return missed


def memory_operand(code, i, rex_x, rex_b):
    """The memory operand whose ModRM byte is code[i] (64-bit addressing): (base register
    number, None or "rip"; index register number or None; scale; displacement; bytes from i;
    whether it has a SIB byte)."""
    modrm = code[i]
    mod, rm = modrm >> 6, modrm & 7
    n, base, index, scale = 1, None, None, 1
    disp_len = {0: 0, 1: 1, 2: 4}[mod]
    if rm == 4:
        sib = code[i + 1]
        n += 1
        scale = 1 << (sib >> 6)
        idx = (sib >> 3 & 7) | rex_x << 3
        index = None if idx == 4 else idx
        if sib & 7 == 5 and mod == 0:
            disp_len = 4  # no base
        else:
            base = (sib & 7) | rex_b << 3
    elif rm == 5 and mod == 0:
        base, disp_len = "rip", 4
    else:
        base = rm | rex_b << 3
    disp = int.from_bytes(code[i + n : i + n + disp_len], "little", signed=True)
    return base, index, scale, disp, n + disp_len, rm == 4


class TileUnit:
    """The AMX-TILE / AMX-BF16 instructions of the guest, executed here on #UD.

    A tile instruction is recognised by its encoding (VEX.128.0F38.W0 49 / 4B / 5C, as the
    manual lists them); anything else that raises #UD stays a fault. Its memory rows are checked
    against the guest's page tables first (a row on an unmapped page is a fault, as on a CPU),
    then amx_tiles.c does the rest on this process's memory — the guest's, at the same addresses.
    After one, the instructions that follow are run here too while they are tile instructions or
    prefetches (no-ops for the result), so that a kernel's run of tile loads and products
    between two pointer increments costs one stop of the emulator."""

    def __init__(self, guest, lib, queries):
        self.guest, self.lib, self.queries = guest, lib, queries
        self.decoded, self.prefetches, self.starts = {}, {}, {}
        self.counts = {}
        self.answers = {}  # (mnemonic, eax, ecx) -> Bochs's answer
        self.probes = {"cpuid": fresh_code(CPUID_PROBE), "xgetbv": fresh_code(XGETBV_PROBE)}
        guest.sync()

    def _code(self, at, n=16):
        """n bytes of guest code at `at` (fewer where the next page is not mapped)."""
        if (at + n - 1) & ~(PAGE - 1) not in self.guest.mapped:
            n = PAGE - (at & (PAGE - 1))
        return ctypes.string_at(at, n) if at & ~(PAGE - 1) in self.guest.mapped else b""

    def decode(self, at):
        """(mnemonic, length, operands) of the tile instruction at `at`, or None."""
        if at in self.decoded:
            return self.decoded[at]
        code = self._code(at)
        insn = None
        if len(code) >= 5 and code[0] == 0xC4 and code[1] & 0x1F == 2 and not code[2] & 0x84:
            r, x, b = (not code[1] & bit for bit in (0x80, 0x40, 0x20))
            vvvv, pp, op, modrm = (~code[2] >> 3) & 0xF, code[2] & 3, code[3], code[4]
            mod, reg, rm = modrm >> 6, modrm >> 3 & 7, modrm & 7
            if not r:  # tmm8–15 do not exist
                if op == 0x49 and vvvv == 0:
                    if pp == 0 and modrm == 0xC0:
                        insn = ("tilerelease", 5, ())
                    elif pp == 3 and mod == 3 and rm == 0:
                        insn = ("tilezero", 5, (reg,))
                    elif pp in (0, 1) and mod != 3 and reg == 0:
                        mem = memory_operand(code, 4, x, b)
                        insn = ("ldtilecfg" if pp == 0 else "sttilecfg", 4 + mem[4], mem)
                elif op == 0x4B and vvvv == 0 and mod != 3 and pp in (1, 2, 3):
                    mem = memory_operand(code, 4, x, b)
                    if mem[5]:  # the tile forms need a SIB byte: its index is the row stride
                        name = {3: "tileloadd", 1: "tileloaddt1", 2: "tilestored"}[pp]
                        insn = (name, 4 + mem[4], (reg, mem))
                elif op == 0x5C and pp == 2 and mod == 3 and not b and vvvv < 8:
                    insn = ("tdpbf16ps", 5, (reg, rm, vvvv))  # dst, src1 (rows x k), src2 (k x cols)
        self.decoded[at] = insn
        return insn

    def prefetch(self, at):
        """The length of the PREFETCHh at `at` (optionally REX-prefixed), or 0."""
        if at not in self.prefetches:
            code, n = self._code(at), 0
            i = 1 if code and 0x40 <= code[0] <= 0x4F else 0
            if len(code) >= i + 3 and code[i] == 0x0F and code[i + 1] == 0x18:
                modrm = code[i + 2]
                if modrm >> 6 != 3 and modrm >> 3 & 7 <= 3:
                    n = i + 2 + memory_operand(code, i + 2, 0, 0)[4]
            self.prefetches[at] = n
        return self.prefetches[at]

    def _gpr(self, st, reg):
        return getattr(st, Guest.GPRS[reg])

    def _address(self, st, mem, next_rip):
        base, index, scale, disp = mem[:4]
        a = next_rip if base == "rip" else (0 if base is None else self._gpr(st, base))
        if index is not None:
            a += self._gpr(st, index) * scale
        return (a + disp) & (2**64 - 1)

    def _rows(self, at, name, start, stride, rows, colsb, write):
        """Faults unless every byte of `rows` rows of `colsb` bytes, `stride` apart, is mapped
        (and writable when written)."""
        mapped, last = self.guest.mapped, None
        for r in range(rows):
            row = (start + r * stride) & (2**64 - 1)
            for page in (row & ~(PAGE - 1), (row + colsb - 1) & ~(PAGE - 1)):
                if page != last:
                    have = mapped.get(page)
                    if have is None or (write and not have[1]):
                        raise GuestFault(f"{name} at {where(at)}: row {r} at {row:#x} is not {'writable' if write else 'mapped'} (#PF on a CPU)")
                    last = page

    def _execute(self, at, insn, st):
        name, length, ops = insn
        lib = self.lib
        if name == "tdpbf16ps":
            rc = lib.amx_tdpbf16ps(*ops)
        elif name == "tilezero":
            rc = lib.amx_tilezero(ops[0])
        elif name == "tilerelease":
            rc = lib.amx_tilerelease()
        elif name in ("ldtilecfg", "sttilecfg"):
            addr = self._address(st, ops, at + length)
            self._rows(at, name, addr, 0, 1, 64, name == "sttilecfg")
            rc = (lib.amx_ldtilecfg if name == "ldtilecfg" else lib.amx_sttilecfg)(addr)
        else:
            t, mem = ops
            base, index, scale, disp = mem[:4]
            start = self._address(st, (base, None, 1, disp), at + length)
            stride = 0 if index is None else self._gpr(st, index) * scale
            stride = (stride + 2**63) % 2**64 - 2**63  # the index register, signed
            geometry = lib.amx_geometry(t)
            rc = 6
            if geometry >= 0:
                self._rows(at, name, start, stride, geometry >> 8, geometry & 0xFF, name == "tilestored")
                rc = (lib.amx_tilestored if name == "tilestored" else lib.amx_tileloadd)(t, start, stride)
        if rc:
            cause = {6: "#UD", 13: "#GP"}.get(rc, rc)
            raise GuestFault(f"{name} at {where(at)} raises {cause} on a CPU with AMX (tile configuration or operands invalid)")
        self.counts[name] = self.counts.get(name, 0) + 1

    def _answer(self, at, mnemonic, length, st):
        """A rewritten CPUID or XGETBV: the guest's own answer (the real instruction, run in the
        guest below the stopped one's stack), with the tiles added."""
        eax, ecx = st.rax & 0xFFFF_FFFF, st.rcx & 0xFFFF_FFFF
        key = (mnemonic, eax, ecx)
        if key not in self.answers:
            out = np.zeros(4, np.uint32)
            args = (eax, ecx) if mnemonic == "cpuid" else (ecx, 0)
            self.guest.call(self.probes[mnemonic], *args, out.ctypes.data, stack_top=st.rsp - 4096)
            a, b, c, d = (int(v) for v in out)
            if mnemonic == "xgetbv":
                if ecx == 0:
                    a |= XTILE_STATE
            elif eax == 7 and ecx == 0:
                d |= 1 << 22 | 1 << 24  # AMX-BF16, AMX-TILE
            elif eax == 0xD and ecx == 0:
                a |= XTILE_STATE  # XCR0 bits the CPU supports
            elif eax == 0x1D:
                # the palette table: palette 1 has 8 KB of tiles, 8 of 1 KB, rows of 64 bytes,
                # at most 16 rows
                a, b, c, d = (1, 0, 0, 0) if ecx == 0 else (8192 | 1024 << 16, 64 | 8 << 16, 16, 0) if ecx == 1 else (0, 0, 0, 0)
            elif eax == 0x1E and ecx == 0:
                a, b, c, d = 0, 16 | 64 << 8, 0, 0  # TMUL: at most K = 16 rows, N = 64 bytes
            self.answers[key] = (a, b, c, d)
        a, b, c, d = self.answers[key]
        if mnemonic == "cpuid":
            st.rax, st.rbx, st.rcx, st.rdx = a, b, c, d
        else:
            st.rax, st.rdx = a, b
        st.rip = at + length
        self.counts[mnemonic] = self.counts.get(mnemonic, 0) + 1

    def step(self, st):
        """Handles the guest's #UD if it is ours (a tile instruction, or a rewritten CPUID /
        XGETBV) and resumes the guest past it; False otherwise. Bochs reports the #UD with rip
        past the instruction (measured: its hook runs before the fault restores rip), so the
        instruction is the one that ends at rip."""
        rip = st.rip
        query = self.queries.get(rip - 2)
        if query is not None:
            self._answer(rip - 2, *query, st)
            self.guest.sess.cpu.state = self.guest._user_state(st)
            return True
        if rip not in self.starts:
            found = [at for at in range(rip - 10, rip - 4) if (d := self.decode(at)) and at + d[1] == rip]
            self.starts[rip] = found[0] if len(found) == 1 else None
        at = self.starts[rip]
        if at is None:
            return False
        insn = self.decode(at)
        while insn is not None:
            self._execute(at, insn, st)
            at += insn[1]
            while n := self.prefetch(at):
                at += n
                self.counts["prefetch (skipped)"] = self.counts.get("prefetch (skipped)", 0) + 1
            insn = self.decode(at)
        st.rip = at
        self.guest.sess.cpu.state = self.guest._user_state(st)
        return True



def shim_library(workdir):
    """The wheel's library names two C23 glibc symbols (glibc ≥ 2.38) whose older forms behave
    the same for its uses; older glibc (Debian 12: 2.36) gets them from this shim."""
    src = os.path.join(workdir, "isoc23_shim.c")
    so = os.path.join(workdir, "isoc23_shim.so")
    with open(src, "w") as f:
        f.write(
            "#include <stdarg.h>\n#include <stdio.h>\n#include <stdlib.h>\n"
            "unsigned long long __isoc23_strtoull(const char *s, char **e, int b)"
            " { return strtoull(s, e, b); }\n"
            "int __isoc23_sscanf(const char *s, const char *f, ...)"
            " { va_list a; va_start(a, f); int r = vsscanf(s, f, a); va_end(a); return r; }\n"
        )
    subprocess.run(["gcc", "-shared", "-fPIC", "-O2", "-o", so, src], check=True)
    return so


def import_bochscpu(workdir):
    try:
        ctypes.CDLL(shim_library(workdir), mode=ctypes.RTLD_GLOBAL)
    except (OSError, subprocess.CalledProcessError) as e:
        raise SystemExit(f"isa_emulation: cannot build the glibc shim with gcc: {e}")
    try:
        import bochscpu
        import bochscpu.cpu
        import bochscpu.memory
    except ImportError as e:
        raise SystemExit(f"isa_emulation: cannot load bochscpu ({e}); bash scripts/setup.sh installs it")

    # the CPU model is a Bochs parameter, read when the first CPU is made
    core = ctypes.CDLL(bochscpu._bochscpu.__file__)
    core.sim_get_param_enum.restype = ctypes.c_void_p
    core.sim_get_param_enum.argtypes = [ctypes.c_char_p]
    param = core.sim_get_param_enum(b"cpu.model")
    if not param:
        raise SystemExit("bochscpu: no cpu.model parameter")
    set_enum = core._ZN15bx_param_enum_c3setEl
    set_enum.argtypes = [ctypes.c_void_p, ctypes.c_long]
    set_enum(param, SANDY_BRIDGE if OPTIONS["baseline"] else SAPPHIRE_RAPIDS)
    return bochscpu


def selected(i, case):
    """Whether case i runs: the ones asked for, else every case but the slow ones (or all);
    under --amx only those on the best bf16 kernel (the others run no tile code), under
    --baseline only those that take the run-time dispatch (the others call a SIMD variant)."""
    if OPTIONS["cases"] is not None:
        return i in OPTIONS["cases"]
    return (
        (OPTIONS["all"] or not case["slow"])
        and (case["bf16"] or not OPTIONS["amx"])
        and (case["dispatched"] or not OPTIONS["baseline"])
    )


def emulated(lib, lib_path, bochscpu, table, tiles):
    """Every case inside the emulator, as the parked worker of a one-thread pool; with the AMX
    tiles when `tiles` (amx_tiles.c, loaded) is given."""
    results = {"outputs": {}, "times": {}, "error": None}
    addr = lambda f: ctypes.cast(f, ctypes.c_void_p).value  # noqa: E731
    buf = np.empty(CAPACITY, dtype=np.float32)
    fs = ctypes.c_uint64()
    worker = lib.ljepa_isa_park_worker(ctypes.byref(fs))
    if not worker:
        raise SystemExit("the library could not start its one-thread pool")
    try:
        debug(f"worker fs base {fs.value:#x}")
        t0 = time.time()
        guest = Guest(bochscpu, fs.value)
        results["pages"] = len(guest.mapped)
        results["setup_s"] = time.time() - t0
        debug(f"guest ready: {len(guest.mapped)} pages")
        # the two workarounds are for AVX-512 instructions, which a baseline guest has none of
        results["bochs_disp8_scales"] = None if OPTIONS["baseline"] else bochs_disp8_scales(guest)
        if not OPTIONS["workarounds"] or OPTIONS["baseline"]:
            results["patched_displacements"] = 0
            guest.emulate_gathers = False
        else:
            results["patched_displacements"] = patch_disp8(lib_path, results["bochs_disp8_scales"])
        debug(f"disp8 scales {results['bochs_disp8_scales']}, patched {results['patched_displacements']}")
        if tiles is not None:
            queries = patch_feature_queries(lib_path)
            results["rewritten_feature_queries"] = len(queries)
            guest.tiles = TileUnit(guest, tiles, queries)
        results["features"] = guest.call(addr(lib.ljepa_isa_features))
        for i in range(len(table)):
            if not selected(i, table[i]):
                continue
            t0 = time.time()
            n = ctypes.c_int64(guest.call(addr(lib.ljepa_isa_case_run), i, 0, buf.ctypes.data, CAPACITY)).value
            results["times"][i] = time.time() - t0
            if n < 0 or n > CAPACITY:
                raise GuestFault(f"case {i} ({table[i]['name']}) returned {n} in the guest")
            results["outputs"][i] = buf[:n].copy()
        results["syscalls"] = guest.syscalls
        results["emulated_gathers"] = guest.emulated_gathers
        if guest.tiles is not None:
            results["tile_unit"] = dict(sorted(guest.tiles.counts.items()))
    except GuestFault as e:
        # The worker is left parked: the guest may have left jobs in its rayon deque or a lock
        # taken, which the worker would meet natively (and its AVX-512 code would not run).
        # The process exits without releasing it.
        results["error"] = str(e)
        return results
    lib.ljepa_isa_release_worker(worker)
    return results


def compare(got, want, tol):
    """(passed, worst |got − want| / (1 + max |want|), share of bit-equal values)."""
    if got.shape != want.shape:
        return False, float("inf"), 0.0
    g, w = got.astype(np.float64), want.astype(np.float64)
    both_nan = np.isnan(g) & np.isnan(w)
    diff = np.where(both_nan, 0.0, np.abs(g - w))
    worst = float(np.nanmax(diff, initial=0.0) / (1.0 + np.nanmax(np.abs(w), initial=0.0)))
    if np.isnan(diff).any():
        worst = float("inf")
    same = float(np.mean(got.view(np.uint32) == want.view(np.uint32))) if got.size else 1.0
    passed = same == 1.0 if tol == 0 else worst <= tol
    return passed, worst, same


def write_summary(path, summary):
    """The summary as JSON at `path`, written whole or not at all (a temporary name, then a rename)."""
    tmp = path + ".part"
    with open(tmp, "w") as f:
        json.dump(summary, f, indent=2)
    os.replace(tmp, path)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--lib", default="target/release/libljepa_isa_check.so")
    ap.add_argument("--json", help="write the summary here")
    ap.add_argument("--cases", help="comma-separated case numbers to run (default: all but the slow ones)")
    ap.add_argument("--all", action="store_true", help="run the slow cases too (full-size encoder: ~3 min each)")
    ap.add_argument("--no-workarounds", action="store_true", help="run without the two Bochs workarounds (shows its bugs)")
    ap.add_argument(
        "--amx",
        action="store_true",
        help="give the guest AMX-TILE and AMX-BF16, executed by this script (scripts/amx_tiles.c); runs the bf16 cases",
    )
    ap.add_argument(
        "--baseline",
        action="store_true",
        help="emulate a Sandy Bridge (neither AVX2 + FMA nor AVX-512) instead; runs the cases that take the run-time dispatch",
    )
    ap.add_argument("--trace", type=int, default=0, metavar="N", help="on a fault, print the last N instructions (slow)")
    ap.add_argument("--verbose", action="store_true")
    ap.add_argument("--native", metavar="NPZ", help=argparse.SUPPRESS)  # the child's mode
    args = ap.parse_args()
    try:
        cases_wanted = None if args.cases is None else {int(c) for c in args.cases.split(",")}
    except ValueError:
        ap.error(f"--cases {args.cases!r}: expected numbers separated by commas")
    OPTIONS.update(verbose=args.verbose, trace=args.trace, cases=cases_wanted, workarounds=not args.no_workarounds)
    if args.amx and args.baseline:
        ap.error("--amx and --baseline: one emulated CPU at a time")
    OPTIONS.update(all=args.all, amx=args.amx, baseline=args.baseline)
    if args.baseline and os.environ.get("GLIBC_TUNABLES") != BASELINE_TUNABLES:
        # glibc reads its tunables at start: run again with them (the native child inherits them)
        env = dict(os.environ, GLIBC_TUNABLES=BASELINE_TUNABLES)
        sys.stdout.flush()
        os.execve(sys.executable, [sys.executable, os.path.abspath(__file__)] + sys.argv[1:], env)
    lib_path = os.path.abspath(args.lib)
    if not os.path.exists(lib_path):
        ap.exit(2, f"{args.lib}: no such library (cargo build --release -p ljepa-isa-check)\n")
    if args.native:
        native(lib_path, args.native)
        return 0
    if args.json and not os.path.isdir(os.path.dirname(os.path.abspath(args.json))):
        ap.exit(2, f"--json {args.json}: no such folder\n")
    # the case table (names, contracts): reading it runs no kernel, so the library's feature
    # detection stays untouched in this process until the guest runs it
    lib = load_library(lib_path)
    table = cases(lib)
    unknown = sorted(c for c in OPTIONS["cases"] or () if not 0 <= c < len(table))
    if unknown:
        ap.exit(2, f"--cases: no case {unknown} (there are {len(table)}: 0–{len(table) - 1})\n")
    # candle's element-wise ops hand large tensors to a pool of its own threads, which the guest
    # cannot start: with one thread it has none (candle_core::utils::barrier_pool). Set before the
    # child starts, so both sides run alike; the guest reads this process's environment.
    os.environ["CANDLE_NUM_THREADS"] = "1"
    # the shim and the native outputs go under the build's target folder (next to the library),
    # not /tmp: a run killed by a timeout leaves them where `cargo clean` finds them
    with tempfile.TemporaryDirectory(prefix="isa-emulation-", dir=os.path.dirname(os.path.dirname(lib_path))) as work:
        npz = os.path.join(work, "native.npz")
        # the child runs the same selection (the options that choose it, passed on)
        child = [sys.executable, os.path.abspath(__file__), "--lib", lib_path, "--native", npz]
        child += (["--cases", args.cases] if args.cases is not None else []) + ["--all"] * args.all + ["--amx"] * args.amx
        child += ["--baseline"] * args.baseline
        subprocess.run(child, check=True)
        ref = np.load(npz)
        bochscpu = import_bochscpu(work)
        try:
            tiles = tile_library(work) if args.amx else None
        except (OSError, subprocess.CalledProcessError) as e:
            raise SystemExit(f"isa_emulation: cannot build scripts/amx_tiles.c with gcc: {e}")
        # the tile unit against its statement in numpy; then that the check catches known slips
        tile_check = (tile_self_check(tiles) + tile_slips_missed(work)) if tiles is not None else []
        if tile_check:
            raise SystemExit("isa_emulation: the tile unit (scripts/amx_tiles.c) fails its own check:\n  " + "\n  ".join(tile_check))
        t0 = time.time()
        emu = emulated(lib, lib_path, bochscpu, table, tiles)
        wall = time.time() - t0
    native_features = describe(int(ref["features"][0]))
    with open(lib_path, "rb") as f:
        lib_sha = hashlib.sha256(f.read()).hexdigest()
    summary = {
        "library": lib_path,
        "library_sha256": lib_sha,
        "bochscpu_python": importlib.metadata.version("bochscpu-python"),
        "cases_selected": None if OPTIONS["cases"] is None else sorted(OPTIONS["cases"]),
        "slow_cases_run": OPTIONS["all"],
        "workarounds": OPTIONS["workarounds"] and not args.baseline,  # AVX-512 ones: none under --baseline
        "native": native_features,
        "emulated": describe(emu.get("features", 0)),
        "emulator": "bochscpu-python, Bochs cpu model "
        + ("corei7_sandy_bridge_2600k (AVX; no FMA, AVX2 or AVX-512)" if args.baseline else "sapphire_rapids")
        + (", AMX-TILE / AMX-BF16 executed by scripts/amx_tiles.c" if args.amx else "" if args.baseline else " (no AMX)"),
        "pages_mapped": emu.get("pages"),
        "guest_syscalls": emu.get("syscalls"),
        "bochs_disp8_scales": emu.get("bochs_disp8_scales"),
        "patched_displacements": emu.get("patched_displacements"),
        "emulated_gathers": emu.get("emulated_gathers"),
        "rewritten_feature_queries": emu.get("rewritten_feature_queries"),
        "tile_unit": emu.get("tile_unit"),
        "tile_unit_self_check": f"passed; each of {len(TILE_SLIPS)} slips in amx_tiles.c fails it" if args.amx else None,
        "wall_s": round(wall, 1),
        "cases": [],
        "error": emu["error"],
    }
    ok = emu["error"] is None
    # the baseline pass can stop inside the host's own libc rather than the toolkit's code: an
    # AMD EPYC guest with AVX-512 runs an AVX string routine (memset's vmovd) that the emulated
    # Sandy Bridge rejects with exception 6. That says nothing about the library, so the pass is
    # skipped, saying so; any other fault still fails it.
    if args.baseline and emu["error"] and re.search(r"guest stopped at rip \S+ \([^)]*libc\.so", emu["error"]):
        summary.update(skipped=f"the emulator stopped inside this host's libc: {emu['error']}", passed=None)
        print(f"isa-emulation --baseline: skipped, {summary['skipped']}")
        if args.json:
            write_summary(args.json, summary)
        return 0
    want = describe(0) if args.baseline else describe(0b1111 | 3 << 8) if args.amx else describe(0b0111 | 2 << 8)
    if ok and summary["emulated"] != want:
        summary["error"] = f"the emulated CPU reports {summary['emulated']}, expected {want}"
        ok = False
    print(f"native:   {native_features['features']}, bf16 kernel {native_features['bf16_kernel']}")
    print(f"emulated: {summary['emulated']['features']}, bf16 kernel {summary['emulated']['bf16_kernel']}")
    for i, case in enumerate(table):
        row = {"name": case["name"], "tolerance": case["tolerance"]}
        got = emu["outputs"].get(i)
        if got is None:
            row["passed"] = not selected(i, case) and emu["error"] is None
            row["run"] = False
            summary["cases"].append(row)
            ok &= row["passed"]
            print(f"{'skip' if row['passed'] else 'FAIL'} {case['name']}: not run")
            continue
        passed, worst, same = compare(got, ref[f"out{i}"], case["tolerance"])
        row.update(values=int(got.size), worst_vs_native=worst, bit_equal_share=same, passed=passed)
        row["emulated_s"] = round(emu["times"][i], 2)
        if case["reference_tolerance"] >= 0:
            rp, rworst, _ = compare(got, ref[f"ref{i}"], case["reference_tolerance"])
            row.update(worst_vs_reference=rworst, reference_tolerance=case["reference_tolerance"])
            row["passed"] = passed and rp
        ok &= row["passed"]
        summary["cases"].append(row)
        contract = "bit-equal" if case["tolerance"] == 0 else f"within {case['tolerance']:g}"
        detail = (
            f"{row.get('bit_equal_share', 0) * 100:6.2f} % bit-equal, worst {row.get('worst_vs_native', float('nan')):.2e}"
            + (f", vs reference {row['worst_vs_reference']:.2e}" if "worst_vs_reference" in row else "")
        )
        print(f"{'ok  ' if row['passed'] else 'FAIL'} {case['name']}: {detail} (contract: {contract})")
    summary["passed"] = bool(ok)
    if summary["error"]:
        print(f"error: {summary['error']}", file=sys.stderr)
    if args.json:
        write_summary(args.json, summary)
    print(f"{'passed' if ok else 'FAILED'} ({wall:.1f} s in the emulator)")
    return 0 if ok else 1


if __name__ == "__main__":
    status = main()
    sys.stdout.flush()
    sys.stderr.flush()
    # no interpreter teardown: the Bochs bindings report their objects as leaked at exit, and a
    # worker left parked after a fault must not be woken
    os._exit(status)
