/* Minimal periodic loop: the machine's own reference for the control loop's timing.
 *
 * usage: loop_reference RATE_HZ SECONDS LO_US HI_US BINS_PER_DECADE N_LOG_BINS PRIORITY CPU
 *
 * Sleeps with clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME) to absolute deadlines
 * t0 + k / RATE_HZ, records each wake-up's lateness in a log-binned histogram laid out like
 * controller.latency_histogram.LatencyHistogram (bin 0: [0, LO_US), bins 1..N: BINS_PER_DECADE
 * per decade up to HI_US, bin N+1: overflow), counts overruns (a tick ending after the next deadline) and
 * skips missed deadlines keeping the phase, like CyclicTimer's "skip" policy. PRIORITY > 0 asks
 * for SCHED_FIFO and mlockall; CPU >= 0 pins the thread. Prints one JSON object on stdout.
 * Built by benchmarks/loop.py with the system compiler: cc -O2 -o loop_reference this.c -lm
 */
#define _GNU_SOURCE
#include <errno.h>
#include <math.h>
#include <sched.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/mman.h>
#include <time.h>

static int64_t now_ns(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (int64_t)ts.tv_sec * 1000000000LL + ts.tv_nsec;
}

static void sleep_until(int64_t t_ns) {
    struct timespec ts = {.tv_sec = t_ns / 1000000000LL, .tv_nsec = t_ns % 1000000000LL};
    while (clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &ts, NULL) == EINTR) {
    }
}

int main(int argc, char **argv) {
    if (argc != 9) {
        fprintf(stderr, "usage: %s RATE_HZ SECONDS LO_US HI_US BINS_PER_DECADE N_LOG_BINS "
                "PRIORITY CPU\n", argv[0]);
        return 2;
    }
    double rate = atof(argv[1]), seconds = atof(argv[2]), lo_us = atof(argv[3]);
    double hi_us = atof(argv[4]);
    int bpd = atoi(argv[5]), n_log = atoi(argv[6]), prio = atoi(argv[7]), cpu = atoi(argv[8]);
    if (!(rate > 0) || !(seconds > 0) || !(lo_us > 0) || !(hi_us > lo_us) || bpd < 1 ||
        n_log < 1) {
        fprintf(stderr, "bad arguments: rate, seconds > 0, 0 < lo_us < hi_us, bins >= 1\n");
        return 2;
    }
    int fifo = 0, locked = 0, pinned = 0;
    if (prio > 0) {
        struct sched_param sp = {.sched_priority = prio};
        fifo = sched_setscheduler(0, SCHED_FIFO, &sp) == 0;
        locked = mlockall(MCL_CURRENT | MCL_FUTURE) == 0;
    }
    if (cpu >= 0) {
        cpu_set_t set;
        CPU_ZERO(&set);
        CPU_SET(cpu, &set);
        pinned = sched_setaffinity(0, sizeof set, &set) == 0;
    }
    int n_bins = n_log + 2;
    int64_t *counts = calloc((size_t)n_bins, sizeof *counts);
    if (!counts) return 1;
    double log_lo = log10(lo_us);
    int64_t period = (int64_t)llround(1e9 / rate);
    int64_t n_ticks = (int64_t)llround(seconds * rate);
    int64_t overruns = 0, skipped = 0, ticks = 0, max_ns = 0, min_ns = INT64_MAX;
    double sum_us = 0.0;
    int64_t first = now_ns() + period, k = 0;
    while (ticks < n_ticks) {
        int64_t deadline = first + k * period;
        sleep_until(deadline);
        int64_t woke = now_ns();
        int64_t late = woke - deadline;
        if (late < 0) late = 0;
        double us = (double)late * 1e-3;
        int i;
        if (us < lo_us) {
            i = 0;
        } else if (us < hi_us) {
            i = 1 + (int)((log10(us) - log_lo) * bpd);
            if (i > n_log) i = n_log; /* rounding just below hi_us */
        } else {
            i = n_log + 1;
        }
        counts[i]++;
        sum_us += us;
        if (late > max_ns) max_ns = late;
        if (late < min_ns) min_ns = late;
        ticks++;
        int64_t end = now_ns(); /* a tick with no work: it ends when it wakes */
        int64_t next = k + 1;
        if (end > first + next * period) {
            overruns++;
            int64_t kk = (end - first) / period + 1;
            skipped += kk - next;
            next = kk;
        }
        k = next;
    }
    printf("{\"ticks\": %lld, \"overruns\": %lld, \"skipped\": %lld, \"min_us\": %.3f, "
           "\"max_us\": %.3f, \"sum_us\": %.3f, \"sched_fifo\": %s, \"memory_locked\": %s, "
           "\"pinned\": %s, \"counts\": [",
           (long long)ticks, (long long)overruns, (long long)skipped, (double)min_ns * 1e-3,
           (double)max_ns * 1e-3, sum_us, fifo ? "true" : "false", locked ? "true" : "false",
           pinned ? "true" : "false");
    for (int j = 0; j < n_bins; j++) printf(j ? ", %lld" : "%lld", (long long)counts[j]);
    printf("]}\n");
    free(counts);
    return 0;
}
