/* LD_PRELOAD helper for jobs/soak.py --exit-trace: log who calls exit()/_exit() with a non-zero
 * status.  Appends the status, the calling thread and a C backtrace to
 * $SOAK_LOGS/rank<OMPI_COMM_WORLD_RANK>.exit, then calls the real function.
 *   gcc -shared -fPIC -O1 -o soak_exit_trace.so jobs/soak_exit_trace.c -ldl
 */
#define _GNU_SOURCE
#include <dlfcn.h>
#include <execinfo.h>
#include <fcntl.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/syscall.h>
#include <unistd.h>

static void trace(const char *what, int status)
{
    const char *dir = getenv("SOAK_LOGS"), *rank = getenv("OMPI_COMM_WORLD_RANK");
    char path[4096], line[256];
    void *frames[64];
    int fd, n;
    if (!dir || !*dir)
        return;
    snprintf(path, sizeof path, "%s/rank%s.exit", dir, rank ? rank : "0");
    fd = open(path, O_WRONLY | O_CREAT | O_APPEND, 0644);
    if (fd < 0)
        return;
    n = snprintf(line, sizeof line, "%s(%d) pid %d tid %ld\n", what, status, (int)getpid(),
                 (long)syscall(SYS_gettid));
    write(fd, line, n);
    n = backtrace(frames, 64);
    backtrace_symbols_fd(frames, n, fd);
    close(fd);
    /* jobs/_soak_rank.py registers faulthandler on SIGUSR2: the Python stacks of every thread
       go to rank<r>.pystack (only while the handler is still installed) */
    struct sigaction sa;
    if (sigaction(SIGUSR2, NULL, &sa) == 0 && sa.sa_handler != SIG_DFL && sa.sa_handler != SIG_IGN)
        raise(SIGUSR2);
}

void exit(int status)
{
    static void (*real)(int);
    if (!real)
        real = (void (*)(int))dlsym(RTLD_NEXT, "exit");
    if (status)
        trace("exit", status);
    real(status);
    __builtin_unreachable();
}

void _exit(int status)
{
    static void (*real)(int);
    if (!real)
        real = (void (*)(int))dlsym(RTLD_NEXT, "_exit");
    if (status)
        trace("_exit", status);
    real(status);
    __builtin_unreachable();
}
