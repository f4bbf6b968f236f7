/* LD_PRELOAD shim: the process sees an x86 CPU without AVX-512, VNNI and AMX, so ONNX Runtime
 * and numpy pick the kernels they would pick on an AVX2-only robot computer.
 *
 * The CPU's CPUID faulting (Linux arch_prctl ARCH_SET_CPUID, flag `cpuid_fault`) makes every
 * CPUID instruction in this process trap; the SIGSEGV handler runs the real CPUID with faulting
 * briefly off, clears those feature bits and steps over the instruction. Libraries read CPUID
 * once when they load, so the trap costs nothing while a model runs. Where faulting is not
 * available the process exits with status 3 and one line, rather than measure the wrong kernels.
 *
 * What stays: the core, its clocks and caches. The figures are the AVX2 kernels on this
 * machine's core, not those of an older AVX2-only core. */
#define _GNU_SOURCE
#include <cpuid.h>
#include <signal.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/syscall.h>
#include <ucontext.h>
#include <unistd.h>

#define ARCH_GET_CPUID 0x1011
#define ARCH_SET_CPUID 0x1012

/* leaf 7 subleaf 0 */
#define L7_EBX_HIDE ((1u << 16) | (1u << 17) | (1u << 21) | (1u << 26) | (1u << 27) | \
                     (1u << 28) | (1u << 30) | (1u << 31))    /* AVX512 F DQ IFMA PF ER CD BW VL */
#define L7_ECX_HIDE ((1u << 1) | (1u << 6) | (1u << 11) | (1u << 12) | (1u << 14))
                     /* AVX512 VBMI VBMI2 VNNI BITALG VPOPCNTDQ */
#define L7_EDX_HIDE ((1u << 2) | (1u << 3) | (1u << 8) | (1u << 22) | (1u << 23) | (1u << 24) | \
                     (1u << 25))  /* 4VNNIW 4FMAPS VP2INTERSECT AMX-BF16 FP16 AMX-TILE AMX-INT8 */
/* leaf 7 subleaf 1 */
#define L71_EAX_HIDE ((1u << 4) | (1u << 5) | (1u << 21) | (1u << 23))
                     /* AVX-VNNI AVX512-BF16 AMX-FP16 AVX-IFMA */
#define L71_EDX_HIDE ((1u << 4) | (1u << 5) | (1u << 10) | (1u << 19))
                     /* AVX-VNNI-INT8 AVX-NE-CONVERT AVX-VNNI-INT16 AVX10 */

static int set_faulting(int on)
{
    return (int)syscall(SYS_arch_prctl, ARCH_SET_CPUID, on ? 0 : 1);
}

static void on_segv(int sig, siginfo_t *info, void *ctx)
{
    ucontext_t *uc = ctx;
    greg_t *r = uc->uc_mcontext.gregs;
    const unsigned char *ip = (const unsigned char *)r[REG_RIP];
    (void)info;
    if (ip[0] != 0x0f || ip[1] != 0xa2) {       /* a real fault: let it crash as it would */
        signal(sig, SIG_DFL);
        return;
    }
    unsigned leaf = (unsigned)r[REG_RAX], sub = (unsigned)r[REG_RCX], a, b, c, d;
    set_faulting(0);
    __cpuid_count(leaf, sub, a, b, c, d);
    set_faulting(1);
    if (leaf == 7 && sub == 0) {
        b &= ~L7_EBX_HIDE;
        c &= ~L7_ECX_HIDE;
        d &= ~L7_EDX_HIDE;
    } else if (leaf == 7 && sub == 1) {
        a &= ~L71_EAX_HIDE;
        d &= ~L71_EDX_HIDE;
    }
    r[REG_RAX] = a;
    r[REG_RBX] = b;
    r[REG_RCX] = c;
    r[REG_RDX] = d;
    r[REG_RIP] += 2;
}

__attribute__((constructor)) static void hide_avx512(void)
{
    struct sigaction sa;
    memset(&sa, 0, sizeof sa);
    sa.sa_sigaction = on_segv;
    sa.sa_flags = SA_SIGINFO | SA_NODEFER;
    sigemptyset(&sa.sa_mask);
    if (sigaction(SIGSEGV, &sa, NULL) != 0 || set_faulting(1) != 0) {
        fprintf(stderr, "hide_avx512: this CPU or kernel has no CPUID faulting (flag cpuid_fault "
                        "in /proc/cpuinfo), so AVX-512 cannot be hidden here\n");
        _exit(3);
    }
    /* children see the mask too (faulting is kept across fork and clone, not execve); this
     * names what was hidden, in /proc/cpuinfo's words, for the reports */
    setenv("PROTEUS_HIDDEN_CPU_FLAGS", "avx512f avx512dq avx512ifma avx512pf avx512er avx512cd "
           "avx512bw avx512vl avx512vbmi avx512_vbmi2 avx512_vnni avx512_bitalg avx512_vpopcntdq "
           "avx512_4vnniw avx512_4fmaps avx512_vp2intersect amx_bf16 avx512_fp16 amx_tile "
           "amx_int8 avx_vnni avx512_bf16 amx_fp16 avx_ifma avx_vnni_int8 avx_ne_convert "
           "avx_vnni_int16 avx10", 1);
}
