/* coflex_fmu_worker: one instance of a standalone coflex FMU, in a process of its own.

   The FMU's binary in the host (loader.c) starts this program for each fmi2Instantiate when
   the host's Python is not the environment the FMU was built from (or when told to: see
   docs/fmus.md), with one end of a socket pair as file descriptor 3. It brings up the
   Python the FMU carries (resources/python: the libraries listed in its standalone.txt,
   then libpython, with global symbols as extension modules expect), loads the FMU's runtime
   (runtime.c, beside this program) and serves the host's fmi2 calls, as wire.h describes,
   until fmi2FreeInstance or until the host is gone (the socket's end of file: a host that
   dies, even by SIGKILL, closes it), then exits. Its log messages go to the host as LOG
   frames; its stdout and stderr to the file the host gave it, whose end the host reports
   if this process dies. Pipelined requests (the host's fmi2Set* calls, sent without waiting)
   and the values read after each step are as wire.h describes. */

#define _GNU_SOURCE
#include <dlfcn.h>
#include <limits.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <unistd.h>

#include "fmi2Functions.h"
#include "wire.h"

#define SOCKET_FD 3
#define RUNTIME_NAME "coflex_fmi2_runtime.so"

static struct {
    fmi2InstantiateTYPE *instantiate;
    fmi2FreeInstanceTYPE *free_instance;
    fmi2SetDebugLoggingTYPE *set_debug_logging;
    fmi2SetupExperimentTYPE *setup_experiment;
    fmi2EnterInitializationModeTYPE *enter_initialization;
    fmi2ExitInitializationModeTYPE *exit_initialization;
    fmi2TerminateTYPE *terminate;
    fmi2ResetTYPE *reset;
    fmi2GetRealTYPE *get_real;
    fmi2GetIntegerTYPE *get_integer;
    fmi2GetBooleanTYPE *get_boolean;
    fmi2GetStringTYPE *get_string;
    fmi2SetRealTYPE *set_real;
    fmi2SetIntegerTYPE *set_integer;
    fmi2SetBooleanTYPE *set_boolean;
    fmi2SetStringTYPE *set_string;
    fmi2DoStepTYPE *do_step;
    fmi2GetFMUstateTYPE *get_state;
    fmi2SetFMUstateTYPE *set_state;
    fmi2FreeFMUstateTYPE *free_state;
    fmi2SerializedFMUstateSizeTYPE *state_size;
    fmi2SerializeFMUstateTYPE *serialize_state;
    fmi2DeSerializeFMUstateTYPE *deserialize_state;
    fmi2GetRealStatusTYPE *get_real_status;
    fmi2GetBooleanStatusTYPE *get_boolean_status;
    void (*use_home)(const char *home);
} api;

static Buffer out_frame, in_frame;
static Inbox inbox;
static int host_gone;

/* While a pipelined request runs, its log messages wait in `queued` (the host is not reading
   then: it may still be writing the rest of its batch); they go out first with the next
   request the host waits for. While the values after a step are read for the host, a log
   message is only counted: such values are not handed out (the host's own fmi2GetReal then
   runs the read again and gets its messages). */
static Buffer queued;
static int deferring, prefetching, prefetch_logged;

/* The first pipelined request since the last reply that returned above fmi2Warning: what it
   was, and its status; later requests are not run until the host has been told. */
static struct {
    fmi2Status status;
    char *call;
    unsigned skipped;
    int warned; /* a pipelined request returned fmi2Warning */
} pipeline;

static void emit_frame(Buffer *frame)
{
    if (prefetching) {
        prefetch_logged++;
        return;
    }
    if (deferring) {
        append_frame(&queued, frame);
        return;
    }
    if (send_frame(SOCKET_FD, frame) != 0) host_gone = 1;
}

/* The runtime's logger: the message as a LOG frame to the host, right away (the runtime
   hands a printf format with '%' doubled). */
static void forward_log(fmi2ComponentEnvironment environment, fmi2String instance, fmi2Status status,
                        fmi2String category, fmi2String message, ...)
{
    (void)environment, (void)instance;
    char *text = NULL;
    va_list args;
    va_start(args, message);
    if (message == NULL || vasprintf(&text, message, args) < 0) text = NULL;
    va_end(args);
    Buffer frame = {0};
    put_u32(&frame, FRAME_LOG);
    put_i32(&frame, (int32_t)status);
    put_string(&frame, category);
    put_string(&frame, text ? text : message);
    emit_frame(&frame);
    free(frame.data);
    free(text);
}

static const fmi2CallbackFunctions callbacks = {forward_log, calloc, free, NULL, NULL};

static void reply(int32_t status) /* out_frame holds the returned values after the header */
{
    memcpy(out_frame.data + sizeof(uint32_t), &status, sizeof status);
    if (send_frame(SOCKET_FD, &out_frame) != 0) host_gone = 1;
}

static void start_reply(void)
{
    buffer_reset(&out_frame);
    put_u32(&out_frame, FRAME_REPLY);
    put_i32(&out_frame, 0);
}

/* An error the worker itself finds (before the runtime runs): a LOG frame. */
static void log_error(fmi2Status status, const char *format, ...)
{
    char text[8192];
    va_list args;
    va_start(args, format);
    vsnprintf(text, sizeof text, format, args);
    va_end(args);
    Buffer frame = {0};
    put_u32(&frame, FRAME_LOG);
    put_i32(&frame, (int32_t)status);
    put_string(&frame, status == fmi2Fatal ? "logStatusFatal" : "logStatusError");
    put_string(&frame, text);
    emit_frame(&frame);
    free(frame.data);
}

/* the FMU's binaries/<platform>/ directory, with a trailing '/' (argv[1]: this program may
   run through the dynamic loader, where /proc/self/exe names the loader) */
static const char *binaries_directory;

static int own_directory(char *path, size_t size)
{
    if (binaries_directory == NULL || strlen(binaries_directory) + 2 > size) return -1;
    snprintf(path, size, "%s/", binaries_directory);
    return 0;
}

static void *need(void *library, const char *name, int *missing)
{
    void *symbol = dlsym(library, name);
    if (symbol == NULL && !*missing) {
        log_error(fmi2Fatal, "fmi2Instantiate: the worker finds no %s in " RUNTIME_NAME, name);
        *missing = 1;
    }
    return symbol;
}

/* The FMU's Python (home: resources/python) and the runtime; 0, or -1 with the reason logged. */
static int bring_up(const char *home)
{
    char path[PATH_MAX + 256], line[PATH_MAX];
    snprintf(path, sizeof path, "%s/standalone.txt", home);
    FILE *manifest = fopen(path, "r");
    if (manifest == NULL) {
        log_error(fmi2Fatal, "fmi2Instantiate: cannot read %s: this FMU carries no Python (build it with "
                  "`coflex build-fmus --standalone`)", path);
        return -1;
    }
    int failed = 0;
    while (!failed && fgets(line, sizeof line, manifest) != NULL) {
        line[strcspn(line, "\r\n")] = '\0';
        /* "preload <path>": the libraries the FMU carries for its modules, in dependency order;
           "libpython <path>": the interpreter, last */
        const char *relative = NULL;
        if (strncmp(line, "preload ", 8) == 0) relative = line + 8;
        else if (strncmp(line, "libpython ", 10) == 0) relative = line + 10;
        if (relative == NULL) continue;
        snprintf(path, sizeof path, "%s/%s", home, relative);
        if (dlopen(path, RTLD_NOW | RTLD_GLOBAL) == NULL) {
            log_error(fmi2Fatal, "fmi2Instantiate: missing library: the worker cannot load %s: %s", path, dlerror());
            failed = 1;
        }
    }
    fclose(manifest);
    if (failed) return -1;
    if (own_directory(path, sizeof path - sizeof RUNTIME_NAME) != 0) {
        log_error(fmi2Fatal, "fmi2Instantiate: the worker cannot find its own directory");
        return -1;
    }
    strcat(path, RUNTIME_NAME);
    void *runtime = dlopen(path, RTLD_NOW | RTLD_LOCAL);
    if (runtime == NULL) {
        log_error(fmi2Fatal, "fmi2Instantiate: missing library: the worker cannot load %s: %s", path, dlerror());
        return -1;
    }
    int missing = 0;
    api.instantiate = need(runtime, "fmi2Instantiate", &missing);
    api.free_instance = need(runtime, "fmi2FreeInstance", &missing);
    api.set_debug_logging = need(runtime, "fmi2SetDebugLogging", &missing);
    api.setup_experiment = need(runtime, "fmi2SetupExperiment", &missing);
    api.enter_initialization = need(runtime, "fmi2EnterInitializationMode", &missing);
    api.exit_initialization = need(runtime, "fmi2ExitInitializationMode", &missing);
    api.terminate = need(runtime, "fmi2Terminate", &missing);
    api.reset = need(runtime, "fmi2Reset", &missing);
    api.get_real = need(runtime, "fmi2GetReal", &missing);
    api.get_integer = need(runtime, "fmi2GetInteger", &missing);
    api.get_boolean = need(runtime, "fmi2GetBoolean", &missing);
    api.get_string = need(runtime, "fmi2GetString", &missing);
    api.set_real = need(runtime, "fmi2SetReal", &missing);
    api.set_integer = need(runtime, "fmi2SetInteger", &missing);
    api.set_boolean = need(runtime, "fmi2SetBoolean", &missing);
    api.set_string = need(runtime, "fmi2SetString", &missing);
    api.do_step = need(runtime, "fmi2DoStep", &missing);
    api.get_state = need(runtime, "fmi2GetFMUstate", &missing);
    api.set_state = need(runtime, "fmi2SetFMUstate", &missing);
    api.free_state = need(runtime, "fmi2FreeFMUstate", &missing);
    api.state_size = need(runtime, "fmi2SerializedFMUstateSize", &missing);
    api.serialize_state = need(runtime, "fmi2SerializeFMUstate", &missing);
    api.deserialize_state = need(runtime, "fmi2DeSerializeFMUstate", &missing);
    api.get_real_status = need(runtime, "fmi2GetRealStatus", &missing);
    api.get_boolean_status = need(runtime, "fmi2GetBooleanStatus", &missing);
    api.use_home = (void (*)(const char *))need(runtime, "coflex_runtime_use_home", &missing);
    if (missing) return -1;
    api.use_home(home);
    return 0;
}



static fmi2ValueReference *references(Buffer *in, size_t *n)
{
    *n = get_u32(in);
    if (in->failed || *n > (in->size - in->read) / sizeof(fmi2ValueReference)) {
        in->failed = 1;
        return NULL;
    }
    fmi2ValueReference *vr = malloc((*n ? *n : 1) * sizeof *vr);
    if (vr != NULL) get(in, vr, *n * sizeof *vr);
    return vr;
}

static fmi2Component component;

/* The call a request makes, for the messages: "fmi2SetReal (value references 3, 4)". */
static char *describe(uint32_t op, Buffer *in)
{
    static const char *const names[] = {
        [OP_SET_DEBUG_LOGGING] = "fmi2SetDebugLogging", [OP_SETUP_EXPERIMENT] = "fmi2SetupExperiment",
        [OP_ENTER_INITIALIZATION] = "fmi2EnterInitializationMode",
        [OP_EXIT_INITIALIZATION] = "fmi2ExitInitializationMode", [OP_TERMINATE] = "fmi2Terminate",
        [OP_RESET] = "fmi2Reset", [OP_SET_REAL] = "fmi2SetReal", [OP_SET_INTEGER] = "fmi2SetInteger",
        [OP_SET_BOOLEAN] = "fmi2SetBoolean", [OP_SET_STRING] = "fmi2SetString", [OP_DO_STEP] = "fmi2DoStep",
        [OP_GET_REAL] = "fmi2GetReal", [OP_GET_INTEGER] = "fmi2GetInteger", [OP_GET_BOOLEAN] = "fmi2GetBoolean",
        [OP_GET_STRING] = "fmi2GetString", [OP_GET_STATE] = "fmi2GetFMUstate", [OP_SET_STATE] = "fmi2SetFMUstate",
        [OP_FREE_STATE] = "fmi2FreeFMUstate", [OP_STATE_SIZE] = "fmi2SerializedFMUstateSize",
        [OP_SERIALIZE_STATE] = "fmi2SerializeFMUstate", [OP_DESERIALIZE_STATE] = "fmi2DeSerializeFMUstate",
        [OP_GET_REAL_STATUS] = "fmi2GetRealStatus", [OP_GET_BOOLEAN_STATUS] = "fmi2GetBooleanStatus"};
    const char *name = op < sizeof names / sizeof *names && names[op] ? names[op] : "a call";
    Buffer text = {0};
    put(&text, name, strlen(name));
    if (op >= OP_SET_REAL && op <= OP_SET_STRING) {
        Buffer copy = *in;
        copy.read = sizeof(uint32_t); /* after the operation */
        uint32_t n = get_u32(&copy);
        char item[32];
        for (uint32_t k = 0; k < n && k < 8 && !copy.failed; k++) {
            snprintf(item, sizeof item, "%s%u", k == 0 ? (n == 1 ? " (value reference " : " (value references ")
                     : ", ", get_u32(&copy));
            put(&text, item, strlen(item));
        }
        if (n > 8) put(&text, ", ...", 5);
        if (n > 0) put(&text, ")", 1);
    }
    put(&text, "", 1);
    return text.failed ? NULL : text.data;
}

static const char *status_name(fmi2Status status)
{
    static const char *const names[] = {"fmi2OK", "fmi2Warning", "fmi2Discard", "fmi2Error", "fmi2Fatal",
                                        "fmi2Pending"};
    return (unsigned)status < 6 ? names[status] : "an unknown status";
}

/* One request's call; its returned values after the header in out_frame. */
static fmi2Status run(Buffer *in, uint32_t op)
{
    fmi2Status status = fmi2Error;
    if (component == NULL) return fmi2Error;
    switch (op) {
    case OP_SET_DEBUG_LOGGING: {
        uint32_t on = get_u32(in), n = get_u32(in);
        char **categories = calloc(n ? n : 1, sizeof *categories);
        for (uint32_t i = 0; categories != NULL && i < n; i++) categories[i] = get_string(in);
        if (categories != NULL && !in->failed)
            status = api.set_debug_logging(component, (fmi2Boolean)on, n, (const fmi2String *)categories);
        for (uint32_t i = 0; categories != NULL && i < n; i++) free(categories[i]);
        free(categories);
        break;
    }
    case OP_SETUP_EXPERIMENT: {
        uint32_t tolerance_defined = get_u32(in);
        double tolerance = get_f64(in), start = get_f64(in);
        uint32_t stop_defined = get_u32(in);
        double stop = get_f64(in);
        status = api.setup_experiment(component, (fmi2Boolean)tolerance_defined, tolerance, start,
                                      (fmi2Boolean)stop_defined, stop);
        break;
    }
    case OP_ENTER_INITIALIZATION: status = api.enter_initialization(component); break;
    case OP_EXIT_INITIALIZATION: status = api.exit_initialization(component); break;
    case OP_TERMINATE: status = api.terminate(component); break;
    case OP_RESET: status = api.reset(component); break;
    case OP_GET_REAL: case OP_GET_INTEGER: case OP_GET_BOOLEAN: case OP_GET_STRING: {
        size_t n;
        fmi2ValueReference *vr = references(in, &n);
        void *values = vr ? calloc(n ? n : 1, 8) : NULL;
        if (values != NULL) {
            if (op == OP_GET_REAL) status = api.get_real(component, vr, n, values);
            else if (op == OP_GET_INTEGER) status = api.get_integer(component, vr, n, values);
            else if (op == OP_GET_BOOLEAN) status = api.get_boolean(component, vr, n, values);
            else status = api.get_string(component, vr, n, values);
            if (status <= fmi2Warning) {
                if (op == OP_GET_REAL) put(&out_frame, values, n * sizeof(fmi2Real));
                else if (op == OP_GET_STRING)
                    for (size_t i = 0; i < n; i++) put_string(&out_frame, ((fmi2String *)values)[i]);
                else put(&out_frame, values, n * sizeof(fmi2Integer));
            }
        }
        free(values);
        free(vr);
        break;
    }
    case OP_SET_REAL: case OP_SET_INTEGER: case OP_SET_BOOLEAN: case OP_SET_STRING: {
        size_t n;
        fmi2ValueReference *vr = references(in, &n);
        size_t item = op == OP_SET_REAL ? sizeof(fmi2Real) : op == OP_SET_STRING ? sizeof(char *) : sizeof(fmi2Integer);
        void *values = vr ? calloc(n ? n : 1, item) : NULL;
        if (values != NULL) {
            if (op == OP_SET_STRING) for (size_t i = 0; i < n; i++) ((char **)values)[i] = get_string(in);
            else get(in, values, n * item);
            if (!in->failed) {
                if (op == OP_SET_REAL) status = api.set_real(component, vr, n, values);
                else if (op == OP_SET_INTEGER) status = api.set_integer(component, vr, n, values);
                else if (op == OP_SET_BOOLEAN) status = api.set_boolean(component, vr, n, values);
                else status = api.set_string(component, vr, n, (const fmi2String *)values);
            }
            if (op == OP_SET_STRING) for (size_t i = 0; i < n; i++) free(((char **)values)[i]);
        }
        free(values);
        free(vr);
        break;
    }
    case OP_DO_STEP: {
        double t = get_f64(in), h = get_f64(in);
        uint32_t no_prior = get_u32(in);
        size_t n;
        fmi2ValueReference *vr = references(in, &n); /* to read after the step */
        if (vr == NULL) break;
        status = api.do_step(component, t, h, (fmi2Boolean)no_prior);
        if (status <= fmi2Warning) {
            fmi2Real *values = n ? calloc(n, sizeof *values) : NULL;
            int read = 0;
            if (values != NULL) {
                prefetching = 1;
                prefetch_logged = 0;
                read = api.get_real(component, vr, n, values) == fmi2OK && prefetch_logged == 0;
                prefetching = 0;
            }
            put_u32(&out_frame, (uint32_t)read);
            if (read) put(&out_frame, values, n * sizeof *values);
            free(values);
        }
        free(vr);
        break;
    }
    case OP_GET_STATE: {
        fmi2FMUstate state = (fmi2FMUstate)(uintptr_t)get_u64(in);
        status = api.get_state(component, &state);
        put_u64(&out_frame, (uint64_t)(uintptr_t)state);
        break;
    }
    case OP_SET_STATE: status = api.set_state(component, (fmi2FMUstate)(uintptr_t)get_u64(in)); break;
    case OP_FREE_STATE: {
        fmi2FMUstate state = (fmi2FMUstate)(uintptr_t)get_u64(in);
        status = api.free_state(component, &state);
        break;
    }
    case OP_STATE_SIZE: {
        size_t size = 0;
        status = api.state_size(component, (fmi2FMUstate)(uintptr_t)get_u64(in), &size);
        put_u64(&out_frame, size);
        break;
    }
    case OP_SERIALIZE_STATE: {
        fmi2FMUstate state = (fmi2FMUstate)(uintptr_t)get_u64(in);
        uint64_t size = get_u64(in);
        char *bytes = size <= MAX_FRAME ? malloc(size ? size : 1) : NULL;
        if (bytes != NULL) {
            status = api.serialize_state(component, state, bytes, size);
            if (status <= fmi2Warning) put(&out_frame, bytes, size);
        }
        free(bytes);
        break;
    }
    case OP_DESERIALIZE_STATE: {
        fmi2FMUstate state = (fmi2FMUstate)(uintptr_t)get_u64(in);
        uint64_t size = get_u64(in);
        if (!in->failed && size <= in->size - in->read) {
            status = api.deserialize_state(component, in->data + in->read, size, &state);
            put_u64(&out_frame, (uint64_t)(uintptr_t)state);
        }
        break;
    }
    case OP_GET_REAL_STATUS: {
        fmi2Real value = 0.0;
        status = api.get_real_status(component, (fmi2StatusKind)get_u32(in), &value);
        put_f64(&out_frame, value);
        break;
    }
    case OP_GET_BOOLEAN_STATUS: {
        fmi2Boolean value = fmi2False;
        status = api.get_boolean_status(component, (fmi2StatusKind)get_u32(in), &value);
        put_i32(&out_frame, value);
        break;
    }
    default:
        log_error(fmi2Error, "the worker got an unknown request %u", op);
        break;
    }
    if (in->failed) {
        log_error(fmi2Error, "the worker got a malformed request %u", op);
        status = fmi2Error;
    }
    return status;
}

/* A pipelined request: run unless one before it failed; no reply. */
static void serve_pipelined(Buffer *in, uint32_t op)
{
    if (pipeline.call != NULL) {
        pipeline.skipped++;
        return;
    }
    start_reply(); /* whatever it returns is not sent */
    deferring = 1;
    fmi2Status status = run(in, op);
    deferring = 0;
    if (status == fmi2Warning) pipeline.warned = 1;
    if (status > fmi2Warning) {
        pipeline.status = status;
        pipeline.call = describe(op, in);
        if (pipeline.call == NULL) pipeline.call = strdup("a set call");
    }
}

/* The report of a pipelined request that failed, by the request `op` that the host waits for. */
static void report_pipelined(uint32_t op, Buffer *in)
{
    char *call = describe(op, in), later[96] = "";
    if (pipeline.skipped > 0)
        snprintf(later, sizeof later, "; %u later pipelined call%s not run either", pipeline.skipped,
                 pipeline.skipped == 1 ? " was" : "s were");
    log_error(pipeline.status == fmi2Fatal ? fmi2Fatal : fmi2Error,
              "%s: %s: the %s before it, sent without waiting for its status, returned %s (its message above)%s",
              op == OP_FREE ? "fmi2FreeInstance" : call ? call : "a call",
              op == OP_FREE ? "freed anyway" : "not run", pipeline.call, status_name(pipeline.status), later);
    free(call);
}

/* One request; 0 to go on, 1 after fmi2FreeInstance. */
static int serve(Buffer *in)
{
    uint32_t word = get_u32(in), op = word & ~PIPELINED;
    if (word & PIPELINED) {
        serve_pipelined(in, op);
        return 0;
    }
    if (queued.size > 0) { /* the pipelined requests' messages first */
        if (write_all(SOCKET_FD, queued.data, queued.size) != 0) host_gone = 1;
        buffer_reset(&queued);
        queued.failed = 0;
    }
    fmi2Status failed = pipeline.call != NULL ? (pipeline.status == fmi2Fatal ? fmi2Fatal : fmi2Error) : fmi2OK;
    if (failed != fmi2OK) report_pipelined(op, in);
    int warned = pipeline.warned;
    free(pipeline.call);
    memset(&pipeline, 0, sizeof pipeline);
    start_reply();
    if (op == OP_INSTANTIATE) {
        fmi2Status status = fmi2Error;
        char *name = get_string(in), *guid, *uri;
        uint32_t type = get_u32(in);
        guid = get_string(in);
        uri = get_string(in);
        uint32_t visible = get_u32(in), logging = get_u32(in);
        char *resources = uri ? resources_path(uri) : NULL;
        if (resources == NULL) {
            log_error(fmi2Fatal, "fmi2Instantiate: no fmuResourceLocation given");
        } else {
            char home[PATH_MAX];
            snprintf(home, sizeof home, "%s/python", resources);
            if (component == NULL && bring_up(home) == 0) {
                component = api.instantiate(name, (fmi2Type)type, guid, uri, &callbacks, (fmi2Boolean)visible,
                                            (fmi2Boolean)logging);
                status = component != NULL ? fmi2OK : fmi2Error;
            }
        }
        free(name), free(guid), free(uri), free(resources);
        reply(status);
        return 0;
    }
    if (op == OP_FREE) {
        if (component != NULL) api.free_instance(component);
        component = NULL;
        reply(fmi2OK);
        return 1;
    }
    if (failed != fmi2OK) {
        reply(failed);
        return 0;
    }
    fmi2Status status = run(in, op);
    if (warned && status < fmi2Warning) status = fmi2Warning;
    reply(status);
    return 0;
}

int main(int argc, char **argv)
{
    if (argc != 2) {
        fprintf(stderr, "usage: %s BINARIES_DIRECTORY (started by a coflex FMU's binary, with its socket as fd 3)\n",
                argv[0]);
        return 2;
    }
    binaries_directory = argv[1];
    /* the host's end of file (it freed the instance without asking, or it died) ends this
       process; the instance's Python objects go with it, as at any process end, and the
       interpreter is never finalized (no exit-time work for a model in between two steps) */
    while (!host_gone && receive_frame(SOCKET_FD, &inbox, &in_frame) == 0) {
        if (serve(&in_frame)) break;
    }
    fflush(stdout);
    fflush(stderr);
    _exit(0);
}
