/* The binary of a coflex FMU as every FMI host loads it (binaries/linux64/<id>.so).

   It links nothing of Python, so it loads in any process. At the first fmi2Instantiate it
   makes Python's C API available to the runtime beside it: the process' own when the host
   runs Python already (fmpy and other Python importers), else the libpython the FMU was
   built with (COFLEX_LIBPYTHON), loaded with global symbols as an interpreter's extension
   modules expect. It then loads runtime.so (fmus/native/runtime.c) from its own directory
   and forwards every fmi2 function to it. */

#define _GNU_SOURCE
#include <dlfcn.h>
#include <limits.h>
#include <pthread.h>
#include <stdio.h>
#include <string.h>

#include "fmi2Functions.h"

#ifndef COFLEX_LIBPYTHON
#define COFLEX_LIBPYTHON ""
#endif
#define RUNTIME_NAME "coflex_fmi2_runtime.so"

/* every forwarded function: name, parameters, arguments */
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
    FORWARDED(MEMBER)
} runtime;

static pthread_once_t load_once = PTHREAD_ONCE_INIT;
static char load_error[PATH_MAX + 512];

static void *resolve(void *library, const char *name)
{
    void *symbol = dlsym(library, name);
    if (symbol == NULL && load_error[0] == '\0') {
        snprintf(load_error, sizeof load_error, "no %s in " RUNTIME_NAME ": %s", name, dlerror());
    }
    return symbol;
}

static void load(void)
{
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
    Dl_info self;
    char path[PATH_MAX];
    if (dladdr((void *)&load, &self) == 0 || self.dli_fname == NULL) {
        snprintf(load_error, sizeof load_error, "cannot find the FMU's binary directory");
        return;
    }
    snprintf(path, sizeof path, "%s", self.dli_fname);
    char *slash = strrchr(path, '/');
    size_t directory = slash ? (size_t)(slash - path + 1) : 0;
    snprintf(path + directory, sizeof path - directory, "%s", RUNTIME_NAME);
    void *library = dlopen(path, RTLD_NOW | RTLD_LOCAL);
    if (library == NULL) {
        snprintf(load_error, sizeof load_error, "cannot load %s: %s", path, dlerror());
        return;
    }
    runtime.fmi2Instantiate = (fmi2InstantiateTYPE *)resolve(library, "fmi2Instantiate");
    runtime.fmi2FreeInstance = (fmi2FreeInstanceTYPE *)resolve(library, "fmi2FreeInstance");
#define RESOLVE(name, parameters, arguments) runtime.name = (name##TYPE *)resolve(library, #name);
    FORWARDED(RESOLVE)
    if (load_error[0] != '\0') runtime.fmi2Instantiate = NULL;
}

const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }

const char *fmi2GetVersion(void) { return fmi2Version; }

fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String fmuGUID,
                              fmi2String fmuResourceLocation, const fmi2CallbackFunctions *functions,
                              fmi2Boolean visible, fmi2Boolean loggingOn)
{
    pthread_once(&load_once, load);
    if (runtime.fmi2Instantiate == NULL) {
        if (functions != NULL && functions->logger != NULL) { /* the message is a format: '%' doubled */
            char message[2 * sizeof load_error], *out = message;
            for (const char *p = load_error; *p; p++) {
                *out++ = *p;
                if (*p == '%') *out++ = '%';
            }
            *out = '\0';
            functions->logger(functions->componentEnvironment, instanceName, fmi2Fatal, "logStatusFatal", message);
        }
        return NULL;
    }
    return runtime.fmi2Instantiate(instanceName, fmuType, fmuGUID, fmuResourceLocation, functions, visible,
                                   loggingOn);
}

/* only reachable with a component, so the runtime is loaded */
void fmi2FreeInstance(fmi2Component c)
{
    if (c != NULL) runtime.fmi2FreeInstance(c);
}

#define FORWARD(name, parameters, arguments) \
    fmi2Status name parameters { return c != NULL ? runtime.name arguments : fmi2Error; }
FORWARDED(FORWARD)
