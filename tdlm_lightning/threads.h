/* The compiled kernels' one way of using threads: the calling thread and n_threads - 1 others
 * each run work on its job, and the call returns when all have finished. The kernels hand out
 * their work from a counter shared through the jobs, so a thread that is descheduled (the
 * other core busy with the noise worker) or cannot start at all leaves its share to the others,
 * and no result depends on which thread took which part. */
#ifndef TDLM_THREADS_H
#define TDLM_THREADS_H

#include <pthread.h>
#include <stddef.h>

#define MAX_THREADS 64

/* Thread t runs work(jobs + t * stride); stride 0 gives every thread the same job. n_threads is
 * clamped to [1, MAX_THREADS]: the caller's jobs must cover that many when stride > 0. */
static inline void run_on_threads(void *(*work)(void *), void *jobs, size_t stride, int n_threads) {
    pthread_t threads[MAX_THREADS];
    int started[MAX_THREADS] = {0};
    for (int t = 1; t < n_threads && t < MAX_THREADS; t++)
        started[t] = pthread_create(&threads[t], 0, work, (char *)jobs + t * stride) == 0;
    work(jobs);
    for (int t = 1; t < n_threads && t < MAX_THREADS; t++)
        if (started[t])
            pthread_join(threads[t], 0);
}

#endif
