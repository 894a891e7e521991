/* LD_PRELOAD shim: the process sees a CPU without some SIMD features (tools/mask_cpu.py).
 *
 * Linux's CPUID faulting (arch_prctl ARCH_SET_CPUID 0, /proc/cpuinfo flag cpuid_fault) makes
 * every CPUID instruction of this process raise SIGSEGV. The handler below runs the real CPUID
 * with faulting briefly off, clears the feature bits of the chosen profile, writes the result
 * into the interrupted thread's registers and steps over the instruction. So onnxruntime's MLAS,
 * numpy and torch pick the kernels they would pick on such a CPU, and those kernels run natively
 * on this one: the instruction set is the other CPU's, the core, caches and clock are this one's.
 *
 * The setting is per thread, inherited by threads and forks, reset by execve (the preload arms it
 * again in the new image). The handler stays installed: a SIGSEGV handler the program installs
 * later (Python's faulthandler, under pytest or -X faulthandler) is recorded through the
 * sigaction/signal wrappers below and called for real faults only. A thread that blocks SIGSEGV
 * and then runs CPUID dies of it (the kernel does not deliver a blocked synchronous fault).
 * Profiles (MEMVLN_MASK_CPU):
 *   avx2            no AVX-512 or AVX10 of any kind, no VNNI (AVX-512 or VEX), no AMX
 *   avx512-novnni   Skylake-SP's AVX-512: F, CD, BW, DQ, VL kept; no VNNI, BF16, FP16, IFMA,
 *                   VBMI(2), BITALG, VPOPCNTDQ, VP2INTERSECT, AVX10 or AMX
 */
#define _GNU_SOURCE
#include <asm/prctl.h>
#include <dlfcn.h>
#include <signal.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/syscall.h>
#include <ucontext.h>
#include <unistd.h>

static struct sigaction previous; /* the program's own SIGSEGV disposition */
static int profile;                /* 0: off, 1: avx2, 2: avx512-novnni */
typedef int (*sigaction_fn)(int, const struct sigaction *, struct sigaction *);
static sigaction_fn real_sigaction;

/* leaf 7 subleaf 0 */
#define B_AVX512F (1u << 16)
#define B_AVX512DQ (1u << 17)
#define B_AVX512IFMA (1u << 21)
#define B_AVX512PF (1u << 26)
#define B_AVX512ER (1u << 27)
#define B_AVX512CD (1u << 28)
#define B_AVX512BW (1u << 30)
#define B_AVX512VL (1u << 31)
#define C_AVX512VBMI (1u << 1)
#define C_AVX512VBMI2 (1u << 6)
#define C_AVX512VNNI (1u << 11)
#define C_AVX512BITALG (1u << 12)
#define C_AVX512VPOPCNTDQ (1u << 14)
#define D_AVX512_4VNNIW (1u << 2)
#define D_AVX512_4FMAPS (1u << 3)
#define D_AVX512VP2INTERSECT (1u << 8)
#define D_AMX_BF16 (1u << 22)
#define D_AVX512FP16 (1u << 23)
#define D_AMX_TILE (1u << 24)
#define D_AMX_INT8 (1u << 25)
/* leaf 7 subleaf 1 */
#define A1_AVXVNNI (1u << 4)
#define A1_AVX512BF16 (1u << 5)
#define A1_AMX_FP16 (1u << 21)
#define D1_AVXVNNIINT8 (1u << 4)
#define D1_AMX_COMPLEX (1u << 8)
#define D1_AVXVNNIINT16 (1u << 10)
#define D1_AVX10 (1u << 19)

static void mask(uint32_t leaf, uint32_t sub, uint32_t r[4]) {
    if (leaf != 7) return;
    if (sub == 0) {
        if (profile == 1) {
            r[1] &= ~(B_AVX512F | B_AVX512DQ | B_AVX512IFMA | B_AVX512PF | B_AVX512ER |
                      B_AVX512CD | B_AVX512BW | B_AVX512VL);
            r[3] &= ~(D_AVX512_4VNNIW | D_AVX512_4FMAPS);
        } else {
            r[1] &= ~(B_AVX512IFMA | B_AVX512PF | B_AVX512ER);
        }
        r[2] &= ~(C_AVX512VBMI | C_AVX512VBMI2 | C_AVX512BITALG | C_AVX512VPOPCNTDQ);
        r[3] &= ~D_AVX512VP2INTERSECT;
        r[2] &= ~C_AVX512VNNI;
        r[3] &= ~(D_AMX_BF16 | D_AVX512FP16 | D_AMX_TILE | D_AMX_INT8);
    } else if (sub == 1) {
        r[0] &= ~(A1_AVXVNNI | A1_AVX512BF16 | A1_AMX_FP16);
        r[3] &= ~(D1_AVXVNNIINT8 | D1_AMX_COMPLEX | D1_AVXVNNIINT16 | D1_AVX10);
    }
}

static void on_segv(int sig, siginfo_t *info, void *ctx) {
    ucontext_t *uc = ctx;
    greg_t *g = uc->uc_mcontext.gregs;
    const unsigned char *ip = (const unsigned char *)g[REG_RIP];
    /* CPUID faulting arrives as a general-protection fault (SI_KERNEL) at a mapped instruction;
     * a page fault (SEGV_MAPERR: maybe at RIP itself) must not be read through */
    if (info && info->si_code == SI_KERNEL && ip[0] == 0x0f && ip[1] == 0xa2) {
        uint32_t leaf = (uint32_t)g[REG_RAX], sub = (uint32_t)g[REG_RCX], r[4];
        syscall(SYS_arch_prctl, ARCH_SET_CPUID, 1);
        __asm__ volatile("cpuid" : "=a"(r[0]), "=b"(r[1]), "=c"(r[2]), "=d"(r[3]) : "a"(leaf), "c"(sub));
        syscall(SYS_arch_prctl, ARCH_SET_CPUID, 0);
        mask(leaf, sub, r);
        g[REG_RAX] = r[0];
        g[REG_RBX] = r[1];
        g[REG_RCX] = r[2];
        g[REG_RDX] = r[3];
        g[REG_RIP] += 2;
        return;
    }
    /* a real fault: hand it to whoever had SIGSEGV before, or die of it */
    if (previous.sa_flags & SA_SIGINFO) {
        previous.sa_sigaction(sig, info, ctx);
        return;
    }
    if (previous.sa_handler != SIG_DFL && previous.sa_handler != SIG_IGN) {
        previous.sa_handler(sig);
        return;
    }
    /* default: returning re-runs the faulting instruction under SIG_DFL, which dumps as usual */
    struct sigaction dfl;
    memset(&dfl, 0, sizeof dfl);
    dfl.sa_handler = SIG_DFL;
    real_sigaction(SIGSEGV, &dfl, NULL);
}

/* The program's SIGSEGV handlers are recorded, not installed, while the mask is armed. */
int sigaction(int sig, const struct sigaction *act, struct sigaction *old) {
    if (!real_sigaction) real_sigaction = (sigaction_fn)dlsym(RTLD_NEXT, "sigaction");
    if (sig != SIGSEGV || !profile) return real_sigaction(sig, act, old);
    if (old) *old = previous;
    if (act) previous = *act;
    return 0;
}

sighandler_t signal(int sig, sighandler_t handler) {
    struct sigaction act, old;
    memset(&act, 0, sizeof act);
    act.sa_handler = handler;
    act.sa_flags = SA_RESTART;
    sigemptyset(&act.sa_mask);
    if (sigaction(sig, &act, &old) != 0) return SIG_ERR;
    return old.sa_handler;
}

__attribute__((constructor)) static void arm(void) {
    const char *p = getenv("MEMVLN_MASK_CPU");
    if (!p || !*p) return;
    if (!strcmp(p, "avx2")) profile = 1;
    else if (!strcmp(p, "avx512-novnni")) profile = 2;
    else {
        fprintf(stderr, "mask_cpu: MEMVLN_MASK_CPU=%s is unknown; expected avx2 or avx512-novnni\n", p);
        _exit(2);
    }
    if (!real_sigaction) real_sigaction = (sigaction_fn)dlsym(RTLD_NEXT, "sigaction");
    struct sigaction sa;
    memset(&sa, 0, sizeof sa);
    sa.sa_sigaction = on_segv;
    sa.sa_flags = SA_SIGINFO | SA_NODEFER;
    sigemptyset(&sa.sa_mask);
    real_sigaction(SIGSEGV, &sa, &previous);
    if (syscall(SYS_arch_prctl, ARCH_SET_CPUID, 0) != 0) {
        perror("mask_cpu: arch_prctl(ARCH_SET_CPUID, 0): this kernel or CPU has no CPUID faulting");
        _exit(2);
    }
}
