/*
 * LD_PRELOAD shim for user-mode-linux (linux.uml), loaded by tools/vcan-vm.
 *
 * Problem: UML 6.1 restores a guest process's FPU state with
 *   ptrace(PTRACE_SETREGSET, pid, NT_X86_XSTATE, {buf, 4096})
 * using a fixed 4 KiB buffer. The host kernel accepts NT_X86_XSTATE writes
 * only when the length equals the host's full XSAVE size (x86 xstateregs_set
 * returns -EFAULT otherwise). On CPUs with AMX that size is 11008 bytes, so
 * UML dies at once with "ptrace set fp regs failed, errno = 14".
 *
 * Fix: on that one request, copy UML's buffer into a zeroed buffer of the
 * host size and pass that instead. Components that do not fit entirely in
 * UML's buffer (AMX tile config/data) were truncated when UML read the
 * state, so their bits in the XSAVE header's xstate_bv are cleared: the
 * host kernel then loads them in their init state instead of the zeros.
 * Every other ptrace request goes to glibc unchanged.
 *
 * UML 6.1 runs its kernel on one host thread (no SMP), so one static buffer
 * serves every call.
 */
#define _GNU_SOURCE
#include <cpuid.h>
#include <dlfcn.h>
#include <elf.h>
#include <errno.h>
#include <stdarg.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#include <sys/ptrace.h>
#include <sys/types.h>
#include <sys/uio.h>

#ifndef NT_X86_XSTATE
#define NT_X86_XSTATE 0x202
#endif

/* Offset of xstate_bv in the XSAVE header (Intel SDM vol. 1, 13.4.2). */
#define XSTATE_BV_OFFSET 512
/* Largest XSAVE area we probe for; 11008 bytes with AMX today. */
#define PROBE_SIZE (64 * 1024)
/* CPUID leaf enumerating XSAVE components (Intel SDM vol. 1, 13.2). */
#define CPUID_XSAVE_LEAF 0xD
/* Components 0 (x87) and 1 (SSE) live in the legacy area; 2..62 are enumerated. */
#define FIRST_EXTENDED_COMPONENT 2
#define LAST_COMPONENT 62

typedef long (*ptrace_fn)(enum __ptrace_request, pid_t, void *, void *);

static ptrace_fn real_ptrace;
static size_t host_xstate_size;     /* 0 = not probed yet */
static unsigned char *host_buffer;

static long call_real(enum __ptrace_request request, pid_t pid, void *addr, void *data)
{
    if (!real_ptrace)
        real_ptrace = (ptrace_fn)dlsym(RTLD_NEXT, "ptrace");
    return real_ptrace(request, pid, addr, data);
}

/* Ask the host kernel for the tracee's full XSAVE area once; it reports the real size. */
static int probe_host_size(pid_t pid)
{
    unsigned char *probe = malloc(PROBE_SIZE);
    struct iovec iov = {probe, PROBE_SIZE};

    if (!probe)
        return -ENOMEM;
    if (call_real(PTRACE_GETREGSET, pid, (void *)NT_X86_XSTATE, &iov) < 0) {
        int err = errno;
        free(probe);
        return -err;
    }
    host_xstate_size = iov.iov_len;
    host_buffer = probe;
    return 0;
}

/* xstate_bv with the bits of components that end beyond guest_len cleared. */
static uint64_t fitting_components(uint64_t xstate_bv, size_t guest_len)
{
    unsigned int eax, ebx, ecx, edx;

    for (unsigned int i = FIRST_EXTENDED_COMPONENT; i <= LAST_COMPONENT; i++) {
        if (!(xstate_bv & (1ULL << i)))
            continue;
        __cpuid_count(CPUID_XSAVE_LEAF, i, eax, ebx, ecx, edx);
        /* eax = size, ebx = offset in the standard (non-compacted) format. */
        if ((size_t)ebx + eax > guest_len)
            xstate_bv &= ~(1ULL << i);
    }
    return xstate_bv;
}

static long set_xstate(pid_t pid, void *addr, struct iovec *guest)
{
    uint64_t xstate_bv;
    struct iovec iov;

    if (!host_xstate_size) {
        int err = probe_host_size(pid);
        if (err) {
            errno = -err;
            return -1;
        }
    }
    if (guest->iov_len >= host_xstate_size || guest->iov_len < XSTATE_BV_OFFSET + sizeof xstate_bv)
        return call_real(PTRACE_SETREGSET, pid, addr, guest);

    memset(host_buffer, 0, host_xstate_size);
    memcpy(host_buffer, guest->iov_base, guest->iov_len);
    memcpy(&xstate_bv, host_buffer + XSTATE_BV_OFFSET, sizeof xstate_bv);
    xstate_bv = fitting_components(xstate_bv, guest->iov_len);
    memcpy(host_buffer + XSTATE_BV_OFFSET, &xstate_bv, sizeof xstate_bv);

    iov.iov_base = host_buffer;
    iov.iov_len = host_xstate_size;
    return call_real(PTRACE_SETREGSET, pid, addr, &iov);
}

long ptrace(enum __ptrace_request request, ...)
{
    va_list ap;
    pid_t pid;
    void *addr, *data;

    va_start(ap, request);
    pid = va_arg(ap, pid_t);
    addr = va_arg(ap, void *);
    data = va_arg(ap, void *);
    va_end(ap);

    if (request == PTRACE_SETREGSET && (uintptr_t)addr == NT_X86_XSTATE && data)
        return set_xstate(pid, addr, (struct iovec *)data);
    return call_real(request, pid, addr, data);
}
