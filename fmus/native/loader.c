/* The binary of a coflex FMU as every FMI host loads it (binaries/linux64/<id>.so).

   It links nothing of Python, so it loads in any process. Each fmi2Instantiate runs the
   instance on one of two paths:
   - in process: Python's C API made available to the runtime beside it (runtime.c): the
     process' own when the host runs Python already (fmpy and other Python importers), else
     the libpython the FMU was built with (COFLEX_LIBPYTHON), loaded with global symbols as an
     interpreter's extension modules expect; then every fmi2 call is forwarded to the runtime.
   - out of process, for FMUs that carry their own Python (`coflex build-fmus --standalone`,
     resources/python/standalone.txt): a worker process (worker.c, beside this library) per
     instance runs the runtime with that Python, and every fmi2 call goes to it over a socket
     (wire.h). Nothing of Python enters the host's process, so any host works: another Python
     version, other numpy or numba versions imported, or no Python at all.
   A standalone FMU runs in process only in the Python environment it was built from (the
   runtime checks the host's sys.prefix), out of process everywhere else;
   COFLEX_FMU_PROCESS=in or =out forces one path (docs/fmus.md).
   Out of process, a co-simulation step costs one round trip to the worker: fmi2Set* calls
   are sent with the next call that waits for a reply (their errors surface there, wire.h),
   and fmi2DoStep's reply carries the Real values the host read after its previous step,
   from which the following fmi2GetReal is answered (COFLEX_FMU_PIPELINE=off: every call
   waits for its reply and nothing is kept). Before each call that waits, the worker is moved
   to the CPU the waiting host thread runs on, if it is not there already (COFLEX_FMU_FOLLOW=off:
   left where the kernel puts it): host and worker then take turns on one CPU, and the wake-ups
   between them stay on it instead of waking a second, idle CPU, which costs a virtual machine
   tens of microseconds each (docs/fmus.md). */

#define _GNU_SOURCE
#include <dlfcn.h>
#include <elf.h>
#include <errno.h>
#include <fcntl.h>
#include <gnu/libc-version.h>
#include <limits.h>
#include <poll.h>
#include <pthread.h>
#include <sched.h>
#include <signal.h>
#include <spawn.h>
#include <stdarg.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/socket.h>
#include <sys/stat.h>
#include <sys/syscall.h>
#include <sys/wait.h>
#include <time.h>
#include <unistd.h>

#include "fmi2Functions.h"
#include "wire.h"

#ifndef COFLEX_LIBPYTHON
#define COFLEX_LIBPYTHON ""
#endif
#define RUNTIME_NAME "coflex_fmi2_runtime.so"
#define WORKER_NAME "coflex_fmu_worker"
#define MODE_VARIABLE "COFLEX_FMU_PROCESS"
#define PIPELINE_VARIABLE "COFLEX_FMU_PIPELINE"
#define FOLLOW_VARIABLE "COFLEX_FMU_FOLLOW"
#define REFCOUNTS_VARIABLE "COFLEX_NUMBA_REFCOUNTS" /* plant/jit.py's */
#define PENDING_LIMIT (1u << 20) /* bytes of set calls kept before one waits for its reply */
#define WANTED_LIMIT 65536       /* value references read after a step */
#define OUTPUT_LINES 20 /* of a dead worker's output, in the error */

extern char **environ;

/* every function forwarded to the runtime in process: name, parameters, arguments */
#define FORWARDED(X)                                                                                          \
    X(fmi2SetDebugLogging, (fmi2Component c, fmi2Boolean on, size_t n, const fmi2String categories[]),          \
      (c, on, n, categories))                                                                                  \
    X(fmi2SetupExperiment, (fmi2Component c, fmi2Boolean td, fmi2Real tol, fmi2Real t0, fmi2Boolean sd,         \
                            fmi2Real stop), (c, td, tol, t0, sd, stop))                                         \
    X(fmi2EnterInitializationMode, (fmi2Component c), (c))                                                      \
    X(fmi2ExitInitializationMode, (fmi2Component c), (c))                                                       \
    X(fmi2Terminate, (fmi2Component c), (c))                                                                    \
    X(fmi2Reset, (fmi2Component c), (c))                                                                        \
    X(fmi2GetReal, (fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Real v[]), (c, vr, n, v))     \
    X(fmi2GetInteger, (fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Integer v[]), (c, vr, n, v)) \
    X(fmi2GetBoolean, (fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Boolean v[]), (c, vr, n, v)) \
    X(fmi2GetString, (fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2String v[]), (c, vr, n, v)) \
    X(fmi2SetReal, (fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Real v[]), (c, vr, n, v)) \
    X(fmi2SetInteger, (fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Integer v[]),        \
      (c, vr, n, v))                                                                                           \
    X(fmi2SetBoolean, (fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Boolean v[]),        \
      (c, vr, n, v))                                                                                           \
    X(fmi2SetString, (fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2String v[]),          \
      (c, vr, n, v))                                                                                           \
    X(fmi2GetFMUstate, (fmi2Component c, fmi2FMUstate *s), (c, s))                                              \
    X(fmi2SetFMUstate, (fmi2Component c, fmi2FMUstate s), (c, s))                                               \
    X(fmi2FreeFMUstate, (fmi2Component c, fmi2FMUstate *s), (c, s))                                             \
    X(fmi2SerializedFMUstateSize, (fmi2Component c, fmi2FMUstate s, size_t *n), (c, s, n))                      \
    X(fmi2SerializeFMUstate, (fmi2Component c, fmi2FMUstate s, fmi2Byte b[], size_t n), (c, s, b, n))           \
    X(fmi2DeSerializeFMUstate, (fmi2Component c, const fmi2Byte b[], size_t n, fmi2FMUstate *s), (c, b, n, s))  \
    X(fmi2GetDirectionalDerivative, (fmi2Component c, const fmi2ValueReference u[], size_t nu,                  \
                                     const fmi2ValueReference k[], size_t nk, const fmi2Real dk[],              \
                                     fmi2Real du[]), (c, u, nu, k, nk, dk, du))                                 \
    X(fmi2SetRealInputDerivatives, (fmi2Component c, const fmi2ValueReference vr[], size_t n,                   \
                                    const fmi2Integer order[], const fmi2Real v[]), (c, vr, n, order, v))       \
    X(fmi2GetRealOutputDerivatives, (fmi2Component c, const fmi2ValueReference vr[], size_t n,                  \
                                     const fmi2Integer order[], fmi2Real v[]), (c, vr, n, order, v))            \
    X(fmi2DoStep, (fmi2Component c, fmi2Real t, fmi2Real h, fmi2Boolean no_prior), (c, t, h, no_prior))         \
    X(fmi2CancelStep, (fmi2Component c), (c))                                                                   \
    X(fmi2GetStatus, (fmi2Component c, const fmi2StatusKind s, fmi2Status *v), (c, s, v))                       \
    X(fmi2GetRealStatus, (fmi2Component c, const fmi2StatusKind s, fmi2Real *v), (c, s, v))                     \
    X(fmi2GetIntegerStatus, (fmi2Component c, const fmi2StatusKind s, fmi2Integer *v), (c, s, v))               \
    X(fmi2GetBooleanStatus, (fmi2Component c, const fmi2StatusKind s, fmi2Boolean *v), (c, s, v))               \
    X(fmi2GetStringStatus, (fmi2Component c, const fmi2StatusKind s, fmi2String *v), (c, s, v))

#define MEMBER(name, parameters, arguments) name##TYPE *name;
static struct {
    fmi2InstantiateTYPE *fmi2Instantiate;
    fmi2FreeInstanceTYPE *fmi2FreeInstance;
    int (*host_is_build_environment)(void);
    FORWARDED(MEMBER)
} runtime;

/* One instance: the runtime's component (in process), or its worker (out of process). */
typedef struct {
    int remote;
    fmi2Component inner;
    char *name;
    fmi2CallbackFunctions callbacks;
    int socket, output; /* the worker's socket, and the file its stdout and stderr go to */
    pid_t pid;
    int dead;
    Buffer frame;
    Inbox inbox;
    char **strings; /* what the last fmi2GetString's pointers point to */
    size_t string_count;
    int pipeline;   /* set calls not waited for, values read with the step (COFLEX_FMU_PIPELINE) */
    int follow;     /* the worker follows the waiting host thread's CPU (COFLEX_FMU_FOLLOW) */
    int worker_cpu; /* the CPU the worker was moved to, -1 while it is free */
    Buffer pending; /* the set calls not sent yet, as frames */
    /* the Real variables the host read since its last fmi2DoStep: read by the next one */
    fmi2ValueReference *wanted;
    size_t wanted_count, wanted_capacity;
    /* what the last fmi2DoStep read for the host, while nothing since could change it */
    int cached;
    fmi2ValueReference *cached_refs;
    fmi2Real *cached_values;
    size_t cached_count, cached_capacity;
} Instance;

/* -- messages to the host ------------------------------------------------------------------ */

/* One message to the host's logger; '%' doubled, as the logger's message is a format. */
static void tell(const fmi2CallbackFunctions *functions, const char *instance, fmi2Status status,
                 const char *category, const char *message)
{
    if (functions == NULL || functions->logger == NULL || message == NULL) return;
    size_t length = strlen(message), percents = 0;
    for (size_t i = 0; i < length; i++) percents += message[i] == '%';
    char *escaped = malloc(length + percents + 1), *out = escaped;
    if (escaped == NULL) return;
    for (size_t i = 0; i < length; i++) {
        *out++ = message[i];
        if (message[i] == '%') *out++ = '%';
    }
    *out = '\0';
    functions->logger(functions->componentEnvironment, instance, status, category ? category : "", escaped);
    free(escaped);
}

static void tellf(const fmi2CallbackFunctions *functions, const char *instance, fmi2Status status,
                  const char *format, ...)
{
    char *message = NULL;
    va_list args;
    va_start(args, format);
    if (vasprintf(&message, format, args) < 0) message = NULL;
    va_end(args);
    tell(functions, instance, status, status == fmi2Fatal ? "logStatusFatal" : "logStatusError",
         message ? message : format);
    free(message);
}

/* -- in process ------------------------------------------------------------------------------ */

static pthread_once_t load_once = PTHREAD_ONCE_INIT;
static char load_error[PATH_MAX + 512];
static char binaries[PATH_MAX]; /* this library's directory, with a trailing '/' */

static void *resolve(void *library, const char *name)
{
    void *symbol = dlsym(library, name);
    if (symbol == NULL && load_error[0] == '\0') {
        snprintf(load_error, sizeof load_error, "no %s in " RUNTIME_NAME ": %s", name, dlerror());
    }
    return symbol;
}

static int find_binaries(void)
{
    Dl_info self;
    if (dladdr((void *)&find_binaries, &self) == 0 || self.dli_fname == NULL) return -1;
    snprintf(binaries, sizeof binaries, "%s", self.dli_fname);
    char *slash = strrchr(binaries, '/');
    if (slash == NULL) snprintf(binaries, sizeof binaries, "./");
    else slash[1] = '\0';
    return 0;
}

/* 1 if the process runs an initialized Python (its C API among the global symbols). */
static int process_runs_python(void)
{
    int (*initialized)(void) = (int (*)(void))dlsym(RTLD_DEFAULT, "Py_IsInitialized");
    return initialized != NULL && initialized();
}

static void load(void)
{
    if (find_binaries() != 0) {
        snprintf(load_error, sizeof load_error, "cannot find the FMU's binary directory");
        return;
    }
    if (dlsym(RTLD_DEFAULT, "Py_IsInitialized") == NULL) { /* no Python in the process yet */
        if (COFLEX_LIBPYTHON[0] == '\0') {
            snprintf(load_error, sizeof load_error,
                     "this host has no Python in it, and the FMU was built without a shared libpython to "
                     "load (rebuild with a Python built with --enable-shared, or load it in a Python host)");
            return;
        }
        if (dlopen(COFLEX_LIBPYTHON, RTLD_NOW | RTLD_GLOBAL) == NULL) {
            snprintf(load_error, sizeof load_error, "cannot load the FMU's Python (%s): %s", COFLEX_LIBPYTHON,
                     dlerror());
            return;
        }
    }
    char path[PATH_MAX + sizeof RUNTIME_NAME];
    snprintf(path, sizeof path, "%s%s", binaries, RUNTIME_NAME);
    void *library = dlopen(path, RTLD_NOW | RTLD_LOCAL);
    if (library == NULL) {
        snprintf(load_error, sizeof load_error, "cannot load %s: %s", path, dlerror());
        return;
    }
    runtime.fmi2Instantiate = (fmi2InstantiateTYPE *)resolve(library, "fmi2Instantiate");
    runtime.fmi2FreeInstance = (fmi2FreeInstanceTYPE *)resolve(library, "fmi2FreeInstance");
    runtime.host_is_build_environment = (int (*)(void))resolve(library, "coflex_runtime_host_is_build_environment");
#define RESOLVE(name, parameters, arguments) runtime.name = (name##TYPE *)resolve(library, #name);
    FORWARDED(RESOLVE)
    if (load_error[0] != '\0') runtime.fmi2Instantiate = NULL;
}

/* -- the path ---------------------------------------------------------------------------------- */

static char *copy(const char *text)
{
    char *result = malloc(strlen(text) + 1);
    if (result != NULL) strcpy(result, text);
    return result;
}



/* The glibc the standalone FMU needs, from its resources/python/standalone.txt ("glibc 2.28",
   and "glibc-why <text>"); 0 if the FMU carries no Python. */
static int read_manifest(const char *resources, char *glibc, size_t glibc_size, char *why, size_t why_size)
{
    char path[PATH_MAX + 64], line[1024];
    snprintf(path, sizeof path, "%s/python/standalone.txt", resources);
    FILE *file = fopen(path, "r");
    if (file == NULL) return 0;
    glibc[0] = why[0] = '\0';
    while (fgets(line, sizeof line, file) != NULL) {
        line[strcspn(line, "\r\n")] = '\0';
        if (strncmp(line, "glibc ", 6) == 0) snprintf(glibc, glibc_size, "%s", line + 6);
        else if (strncmp(line, "glibc-why ", 10) == 0) snprintf(why, why_size, "%s", line + 10);
    }
    fclose(file);
    return 1;
}

static int older_version(const char *have, const char *need) /* "2.17" < "2.28" */
{
    unsigned a = 0, b = 0, c = 0, d = 0;
    sscanf(have, "%u.%u", &a, &b);
    sscanf(need, "%u.%u", &c, &d);
    return a < c || (a == c && b < d);
}

/* -- out of process ------------------------------------------------------------------------- */

/* The last lines the worker wrote to its stdout and stderr. */
static char *worker_output(Instance *i)
{
    struct stat info;
    if (i->output < 0 || fstat(i->output, &info) != 0 || info.st_size <= 0) return copy("(nothing)");
    off_t size = info.st_size, start = size > 16384 ? size - 16384 : 0;
    char *text = malloc((size_t)(size - start) + 1);
    if (text == NULL) return NULL;
    ssize_t n = pread(i->output, text, (size_t)(size - start), start);
    text[n > 0 ? n : 0] = '\0';
    size_t length = strlen(text);
    while (length > 0 && text[length - 1] == '\n') text[--length] = '\0';
    char *from = text + length;
    for (int lines = 0; from > text; from--) {
        if (from[-1] == '\n' && ++lines == OUTPUT_LINES) break;
    }
    char *tail = copy(from);
    free(text);
    return tail;
}

/* The worker is gone (its socket closed, or it cannot be written to): its exit status, the
   end of its output, fmi2Error from now on for this instance. */
static fmi2Status worker_died(Instance *i, const char *call)
{
    if (i->dead) {
        tellf(&i->callbacks, i->name, fmi2Error, "%s: the FMU's worker process (pid %d) is gone", call, (int)i->pid);
        return fmi2Error;
    }
    i->dead = 1;
    char how[128] = "its exit status is unknown (the host reaps its children itself)";
    for (int tries = 0; tries < 5000; tries++) { /* it closed its end: it is exiting */
        int status;
        pid_t done = waitpid(i->pid, &status, WNOHANG);
        if (done == i->pid) {
            if (WIFSIGNALED(status))
                snprintf(how, sizeof how, "killed by signal %d (%s)", WTERMSIG(status), strsignal(WTERMSIG(status)));
            else snprintf(how, sizeof how, "exited with status %d", WEXITSTATUS(status));
            i->pid = -i->pid; /* reaped */
            break;
        }
        if (done < 0) break;
        struct timespec pause = {0, 1000000};
        nanosleep(&pause, NULL);
    }
    char *output = worker_output(i);
    tellf(&i->callbacks, i->name, fmi2Error, "%s: the FMU's worker process (pid %d) died: %s; its last output:\n%s",
          call, (int)(i->pid < 0 ? -i->pid : i->pid), how, output ? output : "(unreadable)");
    free(output);
    return fmi2Error;
}

/* The worker onto the CPU this thread runs on, which it leaves to the worker while it waits
   for the reply. Where the kernel refuses (a CPU outside the worker's cpuset), following stops
   and the worker stays free to run anywhere. */
static void follow_host_cpu(Instance *i)
{
    int cpu = sched_getcpu();
    if (cpu < 0 || cpu >= CPU_SETSIZE || cpu == i->worker_cpu) return;
    cpu_set_t set;
    CPU_ZERO(&set);
    CPU_SET(cpu, &set);
    if (sched_setaffinity(i->pid, sizeof set, &set) != 0) {
        i->follow = 0;
        if (i->worker_cpu >= 0) { /* free again, everywhere the host may run */
            cpu_set_t all;
            if (sched_getaffinity(0, sizeof all, &all) == 0) sched_setaffinity(i->pid, sizeof all, &all);
        }
        i->worker_cpu = -1;
        return;
    }
    i->worker_cpu = cpu;
}

#define YIELD_BUDGET_NS 100000 /* of the host thread's own CPU time, per wait */

/* Until the worker's reply is there: this thread yields its CPU to the worker (which follows
   it there) rather than sleeping, so that the reply needs no wake-up on another CPU. What it
   spends itself doing so is bounded by YIELD_BUDGET_NS (a worker elsewhere, or blocked); then
   the read blocks as before. */
static void yield_until_reply(Instance *i)
{
    struct timespec start, now;
    if (clock_gettime(CLOCK_THREAD_CPUTIME_ID, &start) != 0) return;
    for (;;) {
        struct pollfd ready = {.fd = i->socket, .events = POLLIN};
        if (poll(&ready, 1, 0) != 0) return;
        sched_yield();
        if (clock_gettime(CLOCK_THREAD_CPUTIME_ID, &now) != 0 ||
            (now.tv_sec - start.tv_sec) * 1000000000L + (now.tv_nsec - start.tv_nsec) > YIELD_BUDGET_NS)
            return;
    }
}

/* The request in i->frame to the worker, its log messages to the host's logger, its reply's
   status; the reply's values are then read from i->frame. */
static fmi2Status call(Instance *i, const char *name)
{
    if (i->dead) return worker_died(i, name);
    if (i->follow) follow_host_cpu(i);
    if (i->frame.failed) {
        tellf(&i->callbacks, i->name, fmi2Error, "%s: out of memory", name);
        i->frame.failed = 0;
        return fmi2Error;
    }
    if (i->pending.size > 0) { /* the set calls kept, then this request: one write */
        append_frame(&i->pending, &i->frame);
        int failed = i->pending.failed || write_all(i->socket, i->pending.data, i->pending.size) != 0;
        buffer_reset(&i->pending);
        if (failed) {
            i->pending.failed = 0;
            return worker_died(i, name);
        }
    } else if (send_frame(i->socket, &i->frame) != 0) {
        return worker_died(i, name);
    }
    if (i->worker_cpu >= 0) yield_until_reply(i); /* on the worker's CPU */
    for (;;) {
        if (receive_frame(i->socket, &i->inbox, &i->frame) != 0) return worker_died(i, name);
        uint32_t kind = get_u32(&i->frame);
        int32_t status = get_i32(&i->frame);
        if (kind == FRAME_REPLY) return (fmi2Status)status;
        char *category = get_string(&i->frame), *message = get_string(&i->frame);
        tell(&i->callbacks, i->name, (fmi2Status)status, category, message);
        free(category);
        free(message);
    }
}

/* A new request in i->frame; any but a get may change what the last step read. */
static void request(Instance *i, uint32_t op)
{
    if (op < OP_GET_REAL || op > OP_GET_STRING) i->cached = 0;
    buffer_reset(&i->frame);
    put_u32(&i->frame, op);
}

/* The program interpreter (ELF PT_INTERP) `path` names: to run the worker through it when
   the FMU was unpacked without execute permissions (zipfile's extraction drops them). */
static int interpreter_of(const char *path, char *interpreter, size_t size)
{
    int fd = open(path, O_RDONLY | O_CLOEXEC);
    if (fd < 0) return -1;
    Elf64_Ehdr header;
    int found = -1;
    if (pread(fd, &header, sizeof header, 0) == sizeof header && memcmp(header.e_ident, ELFMAG, SELFMAG) == 0) {
        for (int k = 0; k < header.e_phnum && found != 0; k++) {
            Elf64_Phdr program;
            if (pread(fd, &program, sizeof program, (off_t)(header.e_phoff + (Elf64_Off)k * header.e_phentsize)) !=
                sizeof program)
                break;
            if (program.p_type == PT_INTERP && program.p_filesz < size &&
                pread(fd, interpreter, program.p_filesz, (off_t)program.p_offset) == (ssize_t)program.p_filesz) {
                interpreter[program.p_filesz] = '\0';
                found = 0;
            }
        }
    }
    close(fd);
    return found;
}

/* The worker's environment: the host's, with BLAS single-threaded unless the host says
   otherwise (each worker's OpenBLAS would keep a thread per core spinning between the small
   solves of one instance; a worker per instance multiplies them), and numba's reference counts
   plain increments unless the host says otherwise (the worker runs its compiled code in one
   thread; atomic counts cost a quarter of the plant's step: plant/jit.py). NULL when out of
   memory. */
static char **worker_environment(void)
{
    size_t n = 0;
    while (environ[n] != NULL) n++;
    char **result = malloc((n + 3) * sizeof *result);
    if (result == NULL) return NULL;
    memcpy(result, environ, n * sizeof *result);
    if (getenv("OPENBLAS_NUM_THREADS") == NULL) result[n++] = "OPENBLAS_NUM_THREADS=1";
    if (getenv(REFCOUNTS_VARIABLE) == NULL) result[n++] = REFCOUNTS_VARIABLE "=single-thread";
    result[n] = NULL;
    return result;
}

/* A new worker for `i`, serving on one end of a socket pair; 0, or -1 with the reason told. */
static int start_worker(Instance *i)
{
    char worker[PATH_MAX + sizeof WORKER_NAME], directory[PATH_MAX], interpreter[PATH_MAX];
    snprintf(worker, sizeof worker, "%s%s", binaries, WORKER_NAME);
    snprintf(directory, sizeof directory, "%s", binaries);
    if (access(worker, R_OK) != 0) {
        tellf(&i->callbacks, i->name, fmi2Fatal, "fmi2Instantiate: missing worker: %s: %s", worker, strerror(errno));
        return -1;
    }
    int run_through_interpreter = 0;
    if (access(worker, X_OK) != 0 && chmod(worker, 0755) != 0) {
        if (interpreter_of(worker, interpreter, sizeof interpreter) != 0) {
            tellf(&i->callbacks, i->name, fmi2Fatal, "fmi2Instantiate: %s is not executable and has no ELF interpreter",
                  worker);
            return -1;
        }
        run_through_interpreter = 1;
    }
    int pair[2];
    if (socketpair(AF_UNIX, SOCK_STREAM | SOCK_CLOEXEC, 0, pair) != 0) {
        tellf(&i->callbacks, i->name, fmi2Fatal, "fmi2Instantiate: socketpair: %s", strerror(errno));
        return -1;
    }
    /* the worker's stdout and stderr: an anonymous file the host reads if the worker dies */
    i->output = (int)syscall(SYS_memfd_create, "coflex-worker-output", 1u /* MFD_CLOEXEC */);
    if (i->output < 0) i->output = open("/dev/null", O_WRONLY | O_CLOEXEC);
    /* out of the way of fd 3, so that dup2 clears close-on-exec on the child's copy */
    int child = fcntl(pair[1], F_DUPFD_CLOEXEC, 10);
    close(pair[1]);
    posix_spawn_file_actions_t actions;
    posix_spawn_file_actions_init(&actions);
    posix_spawn_file_actions_addopen(&actions, 0, "/dev/null", O_RDONLY, 0);
    if (i->output >= 0) {
        posix_spawn_file_actions_adddup2(&actions, i->output, 1);
        posix_spawn_file_actions_adddup2(&actions, i->output, 2);
    }
    posix_spawn_file_actions_adddup2(&actions, child, 3);
    posix_spawnattr_t attributes;
    posix_spawnattr_init(&attributes);
    sigset_t none, all;
    sigemptyset(&none);
    sigfillset(&all);
    posix_spawnattr_setsigmask(&attributes, &none);    /* not the host's blocked signals */
    posix_spawnattr_setsigdefault(&attributes, &all); /* nor its ignored ones */
    posix_spawnattr_setflags(&attributes, POSIX_SPAWN_SETSIGMASK | POSIX_SPAWN_SETSIGDEF);
    char *through[] = {interpreter, worker, directory, NULL}, *direct[] = {worker, directory, NULL};
    char **environment = worker_environment();
    int failed = environment == NULL ? ENOMEM
                 : run_through_interpreter
                     ? posix_spawn(&i->pid, interpreter, &actions, &attributes, through, environment)
                     : posix_spawn(&i->pid, worker, &actions, &attributes, direct, environment);
    free(environment);
    posix_spawn_file_actions_destroy(&actions);
    posix_spawnattr_destroy(&attributes);
    close(child);
    if (failed != 0) {
        close(pair[0]);
        tellf(&i->callbacks, i->name, fmi2Fatal, "fmi2Instantiate: cannot start the worker %s: %s", worker,
              strerror(failed));
        return -1;
    }
    i->socket = pair[0];
    return 0;
}

static void free_instance(Instance *i)
{
    if (i->remote) {
        if (!i->dead) {
            request(i, OP_FREE);
            call(i, "fmi2FreeInstance");
        }
        if (i->socket >= 0) close(i->socket); /* the worker's end of file, if it still runs */
        if (i->pid > 0) {
            int status;
            while (waitpid(i->pid, &status, 0) < 0 && errno == EINTR) {
            }
        }
        if (i->output >= 0) close(i->output);
    }
    for (size_t k = 0; k < i->string_count; k++) free(i->strings[k]);
    free(i->strings);
    free(i->pending.data);
    free(i->inbox.data);
    free(i->wanted);
    free(i->cached_refs);
    free(i->cached_values);
    free(i->frame.data);
    free(i->name);
    free(i);
}

static Instance *instantiate_remote(Instance *i, fmi2Type type, fmi2String guid, fmi2String resources,
                                    fmi2Boolean visible, fmi2Boolean logging)
{
    i->remote = 1;
    if (start_worker(i) != 0) {
        i->dead = 1;
        free_instance(i);
        return NULL;
    }
    request(i, OP_INSTANTIATE);
    put_string(&i->frame, i->name);
    put_u32(&i->frame, (uint32_t)type);
    put_string(&i->frame, guid);
    put_string(&i->frame, resources);
    put_u32(&i->frame, (uint32_t)visible);
    put_u32(&i->frame, (uint32_t)logging);
    if (call(i, "fmi2Instantiate") > fmi2Warning) {
        free_instance(i);
        return NULL;
    }
    return i;
}

/* -- fmi2 ---------------------------------------------------------------------------------------- */

const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }

const char *fmi2GetVersion(void) { return fmi2Version; }

fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String fmuGUID,
                              fmi2String fmuResourceLocation, const fmi2CallbackFunctions *functions,
                              fmi2Boolean visible, fmi2Boolean loggingOn)
{
    const char *name = instanceName ? instanceName : "";
    const char *mode = getenv(MODE_VARIABLE), *pipeline = getenv(PIPELINE_VARIABLE), *follow = getenv(FOLLOW_VARIABLE);
    if (mode != NULL && mode[0] != '\0' && strcmp(mode, "in") != 0 && strcmp(mode, "out") != 0 &&
        strcmp(mode, "auto") != 0) {
        tellf(functions, name, fmi2Fatal, "fmi2Instantiate: " MODE_VARIABLE "=%s: expected in, out or auto", mode);
        return NULL;
    }
    if (pipeline != NULL && pipeline[0] != '\0' && strcmp(pipeline, "on") != 0 && strcmp(pipeline, "off") != 0) {
        tellf(functions, name, fmi2Fatal, "fmi2Instantiate: " PIPELINE_VARIABLE "=%s: expected on or off", pipeline);
        return NULL;
    }
    if (follow != NULL && follow[0] != '\0' && strcmp(follow, "on") != 0 && strcmp(follow, "off") != 0) {
        tellf(functions, name, fmi2Fatal, "fmi2Instantiate: " FOLLOW_VARIABLE "=%s: expected on or off", follow);
        return NULL;
    }
    if (binaries[0] == '\0' && find_binaries() != 0) {
        tellf(functions, name, fmi2Fatal, "fmi2Instantiate: cannot find the FMU's binary directory");
        return NULL;
    }
    char *resources = fmuResourceLocation ? resources_path(fmuResourceLocation) : NULL;
    char glibc[1024], why[1024];
    int standalone = resources != NULL && read_manifest(resources, glibc, sizeof glibc, why, sizeof why);
    free(resources);
    int out = 0;
    if (standalone) {
        const char *have = gnu_get_libc_version();
        if (glibc[0] != '\0' && older_version(have, glibc)) {
            tellf(functions, name, fmi2Fatal,
                  "fmi2Instantiate: wrong glibc: this machine has glibc %s, the FMU needs glibc %s or newer (%s)",
                  have, glibc, why[0] ? why : "its Python and packages were built for it");
            return NULL;
        }
        if (mode != NULL && strcmp(mode, "out") == 0) out = 1;
        else if (mode != NULL && strcmp(mode, "in") == 0) out = 0;
        else if (!process_runs_python()) out = 1; /* a native host: keep Python out of it */
        else {
            pthread_once(&load_once, load);
            out = runtime.fmi2Instantiate == NULL || !runtime.host_is_build_environment();
        }
    } else if (mode != NULL && strcmp(mode, "out") == 0) {
        tellf(functions, name, fmi2Fatal, "fmi2Instantiate: " MODE_VARIABLE "=out needs an FMU that carries its own "
              "Python (built with `coflex build-fmus --standalone`); this one runs in process only");
        return NULL;
    }
    Instance *i = calloc(1, sizeof *i);
    if (i == NULL || (i->name = copy(name)) == NULL) {
        free(i);
        return NULL;
    }
    i->socket = i->output = -1;
    i->pipeline = pipeline == NULL || strcmp(pipeline, "off") != 0;
    i->follow = follow == NULL || strcmp(follow, "off") != 0;
    i->worker_cpu = -1;
    if (functions != NULL) i->callbacks = *functions;
    if (out) return instantiate_remote(i, fmuType, fmuGUID, fmuResourceLocation, visible, loggingOn);
    pthread_once(&load_once, load);
    if (runtime.fmi2Instantiate == NULL) {
        tell(functions, name, fmi2Fatal, "logStatusFatal", load_error);
        free_instance(i);
        return NULL;
    }
    i->inner = runtime.fmi2Instantiate(instanceName, fmuType, fmuGUID, fmuResourceLocation, functions, visible,
                                       loggingOn);
    if (i->inner == NULL) {
        free_instance(i);
        return NULL;
    }
    return i;
}

void fmi2FreeInstance(fmi2Component c)
{
    Instance *i = c;
    if (i == NULL) return;
    if (!i->remote) runtime.fmi2FreeInstance(i->inner);
    free_instance(i);
}

/* in process: forwarded; out of process: the remote_ function below */
#define DISPATCH(name, parameters, arguments, remote_call)                \
    fmi2Status name parameters                                            \
    {                                                                     \
        Instance *i = c;                                                  \
        if (i == NULL) return fmi2Error;                                  \
        if (!i->remote) {                                                 \
            c = i->inner;                                                 \
            return runtime.name arguments;                                \
        }                                                                 \
        return remote_call;                                               \
    }

static fmi2Status simple(Instance *i, uint32_t op, const char *name)
{
    request(i, op);
    return call(i, name);
}

static fmi2Status remote_debug_logging(Instance *i, fmi2Boolean on, size_t n, const fmi2String categories[])
{
    request(i, OP_SET_DEBUG_LOGGING);
    put_u32(&i->frame, (uint32_t)on);
    put_u32(&i->frame, (uint32_t)n);
    for (size_t k = 0; k < n; k++) put_string(&i->frame, categories[k]);
    return call(i, "fmi2SetDebugLogging");
}

static fmi2Status remote_setup(Instance *i, fmi2Boolean td, fmi2Real tol, fmi2Real t0, fmi2Boolean sd, fmi2Real stop)
{
    request(i, OP_SETUP_EXPERIMENT);
    put_u32(&i->frame, (uint32_t)td);
    put_f64(&i->frame, tol);
    put_f64(&i->frame, t0);
    put_u32(&i->frame, (uint32_t)sd);
    put_f64(&i->frame, stop);
    return call(i, "fmi2SetupExperiment");
}

static const char *const GET_NAMES[] = {"fmi2GetReal", "fmi2GetInteger", "fmi2GetBoolean", "fmi2GetString"};
static const char *const SET_NAMES[] = {"fmi2SetReal", "fmi2SetInteger", "fmi2SetBoolean", "fmi2SetString"};

/* the position of `ref` in refs[0..count) from `hint` on, or count */
static size_t position_of(const fmi2ValueReference *refs, size_t count, fmi2ValueReference ref, size_t hint)
{
    for (size_t k = 0; k < count; k++) {
        size_t at = (hint + k) % count;
        if (refs[at] == ref) return at;
    }
    return count;
}

/* Remember that the host reads vr[0..n) (each reference once, up to WANTED_LIMIT). */
static void want(Instance *i, const fmi2ValueReference vr[], size_t n)
{
    if (!i->pipeline || (i->wanted_count == n && memcmp(i->wanted, vr, n * sizeof *vr) == 0)) return;
    for (size_t k = 0, hint = 0; k < n && i->wanted_count < WANTED_LIMIT; k++) {
        size_t at = position_of(i->wanted, i->wanted_count, vr[k], hint);
        if (at < i->wanted_count) {
            hint = at + 1;
            continue;
        }
        if (i->wanted_count == i->wanted_capacity) {
            size_t capacity = i->wanted_capacity ? 2 * i->wanted_capacity : 64;
            fmi2ValueReference *grown = realloc(i->wanted, capacity * sizeof *grown);
            if (grown == NULL) return;
            i->wanted = grown;
            i->wanted_capacity = capacity;
        }
        i->wanted[i->wanted_count++] = vr[k];
    }
}

/* fmi2GetReal from what the last step read: 1 if every reference is there. */
static int from_cache(Instance *i, const fmi2ValueReference vr[], size_t n, fmi2Real values[])
{
    if (!i->cached) return 0;
    if (n == i->cached_count && memcmp(vr, i->cached_refs, n * sizeof *vr) == 0) {
        memcpy(values, i->cached_values, n * sizeof *values);
        return 1;
    }
    for (size_t k = 0, hint = 0; k < n; k++) { /* in the host's order, usually the cache's */
        size_t at = position_of(i->cached_refs, i->cached_count, vr[k], hint);
        if (at == i->cached_count) return 0;
        values[k] = i->cached_values[at];
        hint = at + 1;
    }
    return 1;
}

static fmi2Status remote_get(Instance *i, uint32_t op, const fmi2ValueReference vr[], size_t n, void *values)
{
    const char *name = GET_NAMES[op - OP_GET_REAL];
    if (op == OP_GET_REAL && n > 0) {
        want(i, vr, n);
        if (from_cache(i, vr, n, values)) return fmi2OK;
    }
    request(i, op);
    put_u32(&i->frame, (uint32_t)n);
    put(&i->frame, vr, n * sizeof *vr);
    fmi2Status status = call(i, name);
    if (status > fmi2Warning) return status;
    if (op == OP_GET_STRING) {
        char **strings = calloc(n ? n : 1, sizeof *strings);
        for (size_t k = 0; strings != NULL && k < n; k++) strings[k] = get_string(&i->frame);
        if (strings == NULL || i->frame.failed) {
            tellf(&i->callbacks, i->name, fmi2Error, "%s: a short reply from the worker", name);
            if (strings != NULL) for (size_t k = 0; k < n; k++) free(strings[k]);
            free(strings);
            i->frame.failed = 0;
            return fmi2Error;
        }
        for (size_t k = 0; k < i->string_count; k++) free(i->strings[k]);
        free(i->strings);
        i->strings = strings;
        i->string_count = n;
        for (size_t k = 0; k < n; k++) ((fmi2String *)values)[k] = strings[k];
        return status;
    }
    size_t item = op == OP_GET_REAL ? sizeof(fmi2Real) : sizeof(fmi2Integer);
    if (get(&i->frame, values, n * item) != 0) {
        tellf(&i->callbacks, i->name, fmi2Error, "%s: a short reply from the worker", name);
        i->frame.failed = 0;
        return fmi2Error;
    }
    return status;
}

/* Pipelined (wire.h) unless COFLEX_FMU_PIPELINE=off or PENDING_LIMIT bytes of them wait:
   fmi2OK now, and the next call that waits for the worker returns their failure. */
static fmi2Status remote_set(Instance *i, uint32_t op, const fmi2ValueReference vr[], size_t n, const void *values)
{
    const char *name = SET_NAMES[op - OP_SET_REAL];
    int pipelined = i->pipeline && i->pending.size < PENDING_LIMIT;
    request(i, pipelined ? op | PIPELINED : op);
    put_u32(&i->frame, (uint32_t)n);
    put(&i->frame, vr, n * sizeof *vr);
    if (op == OP_SET_STRING) for (size_t k = 0; k < n; k++) put_string(&i->frame, ((const fmi2String *)values)[k]);
    else put(&i->frame, values, n * (op == OP_SET_REAL ? sizeof(fmi2Real) : sizeof(fmi2Integer)));
    if (!pipelined) return call(i, name);
    if (i->dead) return worker_died(i, name);
    if (i->frame.failed) {
        tellf(&i->callbacks, i->name, fmi2Error, "%s: out of memory", name);
        i->frame.failed = 0;
        return fmi2Error;
    }
    append_frame(&i->pending, &i->frame);
    return fmi2OK;
}

/* The step, and the Real variables the host read since the last one read with it. */
static fmi2Status remote_step(Instance *i, fmi2Real t, fmi2Real h, fmi2Boolean no_prior)
{
    request(i, OP_DO_STEP);
    put_f64(&i->frame, t);
    put_f64(&i->frame, h);
    put_u32(&i->frame, (uint32_t)no_prior);
    size_t n = i->wanted_count;
    put_u32(&i->frame, (uint32_t)n);
    put(&i->frame, i->wanted, n * sizeof *i->wanted);
    i->wanted_count = 0;
    fmi2Status status = call(i, "fmi2DoStep");
    if (status > fmi2Warning || get_u32(&i->frame) != 1) return status;
    if (n > i->cached_capacity) {
        fmi2ValueReference *refs = realloc(i->cached_refs, n * sizeof *refs);
        if (refs != NULL) i->cached_refs = refs;
        fmi2Real *values = realloc(i->cached_values, n * sizeof *values);
        if (values != NULL) i->cached_values = values;
        if (refs == NULL || values == NULL) return status; /* read by the host's own fmi2GetReal */
        i->cached_capacity = n;
    }
    if (get(&i->frame, i->cached_values, n * sizeof *i->cached_values) != 0) {
        i->frame.failed = 0;
        return status;
    }
    memcpy(i->cached_refs, i->wanted, n * sizeof *i->cached_refs);
    i->cached_count = n;
    i->cached = 1;
    return status;
}

/* an FMU state of a worker is the worker's own pointer, which only it dereferences */
static fmi2Status remote_get_state(Instance *i, fmi2FMUstate *state)
{
    if (state == NULL) return fmi2Error;
    request(i, OP_GET_STATE);
    put_u64(&i->frame, (uint64_t)(uintptr_t)*state);
    fmi2Status status = call(i, "fmi2GetFMUstate");
    if (status <= fmi2Warning) *state = (fmi2FMUstate)(uintptr_t)get_u64(&i->frame);
    return status;
}

static fmi2Status remote_state(Instance *i, uint32_t op, fmi2FMUstate state, const char *name)
{
    request(i, op);
    put_u64(&i->frame, (uint64_t)(uintptr_t)state);
    return call(i, name);
}

static fmi2Status remote_free_state(Instance *i, fmi2FMUstate *state)
{
    if (state == NULL || *state == NULL) return fmi2OK;
    fmi2Status status = i->dead ? fmi2OK : remote_state(i, OP_FREE_STATE, *state, "fmi2FreeFMUstate");
    *state = NULL;
    return status;
}

static fmi2Status remote_state_size(Instance *i, fmi2FMUstate state, size_t *size)
{
    if (size == NULL) return fmi2Error;
    fmi2Status status = remote_state(i, OP_STATE_SIZE, state, "fmi2SerializedFMUstateSize");
    if (status <= fmi2Warning) *size = (size_t)get_u64(&i->frame);
    return status;
}

static fmi2Status remote_serialize(Instance *i, fmi2FMUstate state, fmi2Byte bytes[], size_t size)
{
    request(i, OP_SERIALIZE_STATE);
    put_u64(&i->frame, (uint64_t)(uintptr_t)state);
    put_u64(&i->frame, size);
    fmi2Status status = call(i, "fmi2SerializeFMUstate");
    if (status <= fmi2Warning && get(&i->frame, bytes, size) != 0) {
        i->frame.failed = 0;
        return fmi2Error;
    }
    return status;
}

static fmi2Status remote_deserialize(Instance *i, const fmi2Byte bytes[], size_t size, fmi2FMUstate *state)
{
    if (state == NULL) return fmi2Error;
    request(i, OP_DESERIALIZE_STATE);
    put_u64(&i->frame, (uint64_t)(uintptr_t)*state);
    put_u64(&i->frame, size);
    put(&i->frame, bytes, size);
    fmi2Status status = call(i, "fmi2DeSerializeFMUstate");
    if (status <= fmi2Warning) *state = (fmi2FMUstate)(uintptr_t)get_u64(&i->frame);
    return status;
}

static fmi2Status remote_real_status(Instance *i, fmi2StatusKind kind, fmi2Real *value)
{
    if (value == NULL) return fmi2Discard;
    request(i, OP_GET_REAL_STATUS);
    put_u32(&i->frame, (uint32_t)kind);
    fmi2Status status = call(i, "fmi2GetRealStatus");
    if (status <= fmi2Warning) *value = get_f64(&i->frame);
    return status;
}

static fmi2Status remote_boolean_status(Instance *i, fmi2StatusKind kind, fmi2Boolean *value)
{
    if (value == NULL) return fmi2Discard;
    request(i, OP_GET_BOOLEAN_STATUS);
    put_u32(&i->frame, (uint32_t)kind);
    fmi2Status status = call(i, "fmi2GetBooleanStatus");
    if (status <= fmi2Warning) *value = (fmi2Boolean)get_i32(&i->frame);
    return status;
}

static fmi2Status unsupported(Instance *i, const char *name)
{
    tellf(&i->callbacks, i->name, fmi2Error, "%s is not supported by this FMU", name);
    return fmi2Error;
}

DISPATCH(fmi2SetDebugLogging, (fmi2Component c, fmi2Boolean on, size_t n, const fmi2String categories[]),
         (c, on, n, categories), remote_debug_logging(i, on, n, categories))
DISPATCH(fmi2SetupExperiment, (fmi2Component c, fmi2Boolean td, fmi2Real tol, fmi2Real t0, fmi2Boolean sd,
                               fmi2Real stop), (c, td, tol, t0, sd, stop), remote_setup(i, td, tol, t0, sd, stop))
DISPATCH(fmi2EnterInitializationMode, (fmi2Component c), (c),
         simple(i, OP_ENTER_INITIALIZATION, "fmi2EnterInitializationMode"))
DISPATCH(fmi2ExitInitializationMode, (fmi2Component c), (c),
         simple(i, OP_EXIT_INITIALIZATION, "fmi2ExitInitializationMode"))
DISPATCH(fmi2Terminate, (fmi2Component c), (c), simple(i, OP_TERMINATE, "fmi2Terminate"))
DISPATCH(fmi2Reset, (fmi2Component c), (c), simple(i, OP_RESET, "fmi2Reset"))
DISPATCH(fmi2GetReal, (fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Real v[]), (c, vr, n, v),
         remote_get(i, OP_GET_REAL, vr, n, v))
DISPATCH(fmi2GetInteger, (fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Integer v[]), (c, vr, n, v),
         remote_get(i, OP_GET_INTEGER, vr, n, v))
DISPATCH(fmi2GetBoolean, (fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Boolean v[]), (c, vr, n, v),
         remote_get(i, OP_GET_BOOLEAN, vr, n, v))
DISPATCH(fmi2GetString, (fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2String v[]), (c, vr, n, v),
         remote_get(i, OP_GET_STRING, vr, n, v))
DISPATCH(fmi2SetReal, (fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Real v[]), (c, vr, n, v),
         remote_set(i, OP_SET_REAL, vr, n, v))
DISPATCH(fmi2SetInteger, (fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Integer v[]),
         (c, vr, n, v), remote_set(i, OP_SET_INTEGER, vr, n, v))
DISPATCH(fmi2SetBoolean, (fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Boolean v[]),
         (c, vr, n, v), remote_set(i, OP_SET_BOOLEAN, vr, n, v))
DISPATCH(fmi2SetString, (fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2String v[]),
         (c, vr, n, v), remote_set(i, OP_SET_STRING, vr, n, v))
DISPATCH(fmi2GetFMUstate, (fmi2Component c, fmi2FMUstate *s), (c, s), remote_get_state(i, s))
DISPATCH(fmi2SetFMUstate, (fmi2Component c, fmi2FMUstate s), (c, s),
         remote_state(i, OP_SET_STATE, s, "fmi2SetFMUstate"))
DISPATCH(fmi2FreeFMUstate, (fmi2Component c, fmi2FMUstate *s), (c, s), remote_free_state(i, s))
DISPATCH(fmi2SerializedFMUstateSize, (fmi2Component c, fmi2FMUstate s, size_t *n), (c, s, n),
         remote_state_size(i, s, n))
DISPATCH(fmi2SerializeFMUstate, (fmi2Component c, fmi2FMUstate s, fmi2Byte b[], size_t n), (c, s, b, n),
         remote_serialize(i, s, b, n))
DISPATCH(fmi2DeSerializeFMUstate, (fmi2Component c, const fmi2Byte b[], size_t n, fmi2FMUstate *s), (c, b, n, s),
         remote_deserialize(i, b, n, s))
DISPATCH(fmi2GetDirectionalDerivative, (fmi2Component c, const fmi2ValueReference u[], size_t nu,
                                        const fmi2ValueReference k[], size_t nk, const fmi2Real dk[], fmi2Real du[]),
         (c, u, nu, k, nk, dk, du), unsupported(i, "fmi2GetDirectionalDerivative"))
DISPATCH(fmi2SetRealInputDerivatives, (fmi2Component c, const fmi2ValueReference vr[], size_t n,
                                       const fmi2Integer order[], const fmi2Real v[]), (c, vr, n, order, v),
         unsupported(i, "fmi2SetRealInputDerivatives"))
DISPATCH(fmi2GetRealOutputDerivatives, (fmi2Component c, const fmi2ValueReference vr[], size_t n,
                                        const fmi2Integer order[], fmi2Real v[]), (c, vr, n, order, v),
         unsupported(i, "fmi2GetRealOutputDerivatives"))
DISPATCH(fmi2DoStep, (fmi2Component c, fmi2Real t, fmi2Real h, fmi2Boolean no_prior), (c, t, h, no_prior),
         remote_step(i, t, h, no_prior))
DISPATCH(fmi2CancelStep, (fmi2Component c), (c), unsupported(i, "fmi2CancelStep"))
DISPATCH(fmi2GetStatus, (fmi2Component c, const fmi2StatusKind s, fmi2Status *v), (c, s, v),
         unsupported(i, "fmi2GetStatus (doStep never returns fmi2Pending)"))
DISPATCH(fmi2GetRealStatus, (fmi2Component c, const fmi2StatusKind s, fmi2Real *v), (c, s, v),
         remote_real_status(i, s, v))
DISPATCH(fmi2GetIntegerStatus, (fmi2Component c, const fmi2StatusKind s, fmi2Integer *v), (c, s, v), fmi2Discard)
DISPATCH(fmi2GetBooleanStatus, (fmi2Component c, const fmi2StatusKind s, fmi2Boolean *v), (c, s, v),
         remote_boolean_status(i, s, v))
DISPATCH(fmi2GetStringStatus, (fmi2Component c, const fmi2StatusKind s, fmi2String *v), (c, s, v), fmi2Discard)
