/* The platform's own real-time floor: a thread under SCHED_FIFO (where permitted), pinned to CPU 0,
 * wakes at every 2 ms deadline (clock_nanosleep, absolute) for a chosen time and does nothing else.
 * Lateness is this machine's (kernel, hypervisor) and no code of ours: a wake-up more than one period
 * late is counted as the flight stack's loop would count it (an overrun, flightstack/runtime/clock.py),
 * and the schedule re-anchored there, as that clock does, so that one stall counts once.
 *
 *     gcc -O2 -o /tmp/platform_jitter tools/platform_jitter.c && /tmp/platform_jitter [seconds] [period_us]
 *
 * Prints: policy, wake-ups, late p50 / p99 / p99.9 / max [ms], wake-ups late by > 0.5 ms, > 1 ms and
 * > one period, and the steal time the hypervisor took meanwhile (/proc/stat), as one JSON line. */
#define _GNU_SOURCE
#include <sched.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

static int cmp(const void *a, const void *b) {
    double x = *(const double *)a, y = *(const double *)b;
    return (x > y) - (x < y);
}

static long long steal_jiffies(void) {
    FILE *f = fopen("/proc/stat", "r");
    long long v[8] = {0};
    if (!f) return -1;
    if (fscanf(f, "cpu %lld %lld %lld %lld %lld %lld %lld %lld", &v[0], &v[1], &v[2], &v[3], &v[4], &v[5], &v[6], &v[7]) != 8) v[7] = -1;
    fclose(f);
    return v[7];
}

int main(int argc, char **argv) {
    double seconds = argc > 1 ? atof(argv[1]) : 60.0;
    long period_ns = (argc > 2 ? atol(argv[2]) : 2000) * 1000L;
    long n = (long)(seconds * 1e9 / period_ns);
    if (n <= 0) { fprintf(stderr, "usage: platform_jitter [seconds > 0] [period_us > 0]\n"); return 2; }
    double *late = malloc(sizeof(double) * n);
    cpu_set_t set; CPU_ZERO(&set); CPU_SET(0, &set);
    sched_setaffinity(0, sizeof(set), &set);
    struct sched_param sp = {.sched_priority = 50};
    const char *policy = sched_setscheduler(0, SCHED_FIFO, &sp) == 0 ? "SCHED_FIFO" : "SCHED_OTHER";
    long long steal0 = steal_jiffies();
    struct timespec due, now;
    clock_gettime(CLOCK_MONOTONIC, &due);
    for (long i = 0; i < n; i++) {
        due.tv_nsec += period_ns;
        while (due.tv_nsec >= 1000000000L) { due.tv_nsec -= 1000000000L; due.tv_sec++; }
        clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &due, NULL);
        clock_gettime(CLOCK_MONOTONIC, &now);
        late[i] = ((now.tv_sec - due.tv_sec) * 1e9 + (now.tv_nsec - due.tv_nsec)) / 1e6;
        if (late[i] > period_ns / 1e6) due = now;   /* re-anchor, as the loop's clock does: one stall, one overrun */
    }
    long long steal1 = steal_jiffies();
    long over_half = 0, over_1 = 0, over_period = 0;
    for (long i = 0; i < n; i++) {
        over_half += late[i] > 0.5; over_1 += late[i] > 1.0; over_period += late[i] > period_ns / 1e6;
    }
    qsort(late, n, sizeof(double), cmp);
    printf("{\"policy\": \"%s\", \"wakeups\": %ld, \"late_ms_p50\": %.4f, \"late_ms_p99\": %.4f, "
           "\"late_ms_p999\": %.4f, \"late_ms_max\": %.3f, \"late_over_0.5ms\": %ld, \"late_over_1ms\": %ld, "
           "\"late_over_one_period\": %ld, \"steal_jiffies\": %lld}\n", policy, n, late[n / 2], late[(long)(n * 0.99)],
           late[(long)(n * 0.999)], late[n - 1], over_half, over_1, over_period, steal1 - steal0);
    free(late);
    return 0;
}
