/* The FMI 2.0 co-simulation runtime of coflex's FMUs: runs the FMU's pythonfmu Fmi2Slave
   class in an embedded CPython.

   pythonfmu writes the FMU (model description, the slave class and its sources under
   resources/); this library, not pythonfmu's own binary, runs it (docs/fmus.md says why):
   - when the host has no interpreter yet, it starts the one the FMU was built with, as that
     environment's python would start (its site-packages), without signal handlers;
   - every Python reference kept here has one owner and is released once: a Python exception
     becomes fmi2Error with its traceback in the log, the instance stays valid to free;
   - nothing here runs at process exit, so no host's exit path touches Python.

   The FMU's loader (loader.c), which makes libpython's symbols global first, loads this
   library with local symbols and forwards the host's fmi2 calls to its fmi2 functions.

   Built by fmus/native.py for one interpreter: COFLEX_PYTHON_EXECUTABLE (the environment's
   python) and COFLEX_SITE_DIRS (its site-packages, ':'-separated). */

#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <pthread.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi2Functions.h"

#ifndef COFLEX_PYTHON_EXECUTABLE
#error "COFLEX_PYTHON_EXECUTABLE (the build environment's python) must be defined"
#endif
#ifndef COFLEX_SITE_DIRS
#define COFLEX_SITE_DIRS ""
#endif
#ifndef COFLEX_BUILD_PREFIX
#define COFLEX_BUILD_PREFIX ""
#endif

#define STRINGIFY_(x) #x
#define STRINGIFY(x) STRINGIFY_(x)
#define BUILT_FOR_VERSION STRINGIFY(PY_MAJOR_VERSION) "." STRINGIFY(PY_MINOR_VERSION)

/* The value references of a component's last get or set call of one type, and the tuple the
   slave was handed for them: a master passes the same references every step, so the tuple is
   built once and the slave recognizes it by identity (fmus/slave_rules.py). */
typedef struct {
    fmi2ValueReference *refs;
    size_t count;
    PyObject *tuple;
} References;

typedef struct {
    char *name;
    char *resources;
    fmi2CallbackFunctions callbacks;
    int visible;
    int logging_on;
    size_t category_count; /* fmi2SetDebugLogging's categories; 0: all */
    char **categories;
    PyObject *slave_class;
    PyObject *slave;
    PyObject *log_queue;     /* the slave's list of pending LogMsg */
    PyObject *string_values; /* bytes the last fmi2GetString's pointers point into */
    double last_successful_time;
    int wants_to_terminate;
    References last_refs[2][4]; /* [get, set][Real, Integer, Boolean, String] */
} Component;

/* -- the host's logger ------------------------------------------------------------------ */

static int category_enabled(const Component *c, const char *category)
{
    if (!c->logging_on) return 0;
    if (c->category_count == 0 || category == NULL) return 1;
    for (size_t i = 0; i < c->category_count; i++) {
        if (strcmp(c->categories[i], category) == 0) return 1;
    }
    return 0;
}

/* One message to the host; '%' doubled, as the logger's message is a printf format. Messages
   of status OK are debug logging (only when enabled); warnings and worse always go out. */
static void emit(const Component *c, fmi2Status status, const char *category, const char *message)
{
    if (c->callbacks.logger == NULL) return;
    if (status == fmi2OK && !category_enabled(c, category)) return;
    size_t length = strlen(message), percents = 0;
    for (size_t i = 0; i < length; i++) percents += message[i] == '%';
    char *escaped = malloc(length + percents + 1);
    if (escaped == NULL) return;
    char *out = escaped;
    for (size_t i = 0; i < length; i++) {
        *out++ = message[i];
        if (message[i] == '%') *out++ = '%';
    }
    *out = '\0';
    c->callbacks.logger(c->callbacks.componentEnvironment, c->name, status, category, escaped);
    free(escaped);
}

/* emit() of a printf-formatted message, whatever its length (a traceback is never cut). */
static void emitf(const Component *c, fmi2Status status, const char *category, const char *format, ...)
{
    va_list args, again;
    va_start(args, format);
    va_copy(again, args);
    int length = vsnprintf(NULL, 0, format, args);
    va_end(args);
    char *message = length >= 0 ? malloc((size_t)length + 1) : NULL;
    if (message != NULL) {
        vsnprintf(message, (size_t)length + 1, format, again);
        emit(c, status, category, message);
        free(message);
    } else {
        emit(c, status, category, format); /* out of memory: the message's pattern at least */
    }
    va_end(again);
}

/* -- Python errors and the slave's messages (the GIL held) --------------------------------- */

/* The pending exception with its traceback, logged as fmi2Error for `call`; cleared. */
static fmi2Status python_error(const Component *c, const char *call)
{
    PyObject *type, *value, *traceback;
    PyErr_Fetch(&type, &value, &traceback);
    PyErr_NormalizeException(&type, &value, &traceback);
    PyObject *cause = NULL, *text = NULL;
    PyObject *module = PyImport_ImportModule("traceback");
    if (module != NULL && type != NULL) {
        PyObject *empty = PyUnicode_FromString("");
        /* the exception itself first (what is wrong: "ModuleNotFoundError: No module named
           'numba'"), then where: the whole traceback */
        PyObject *only = PyObject_CallMethod(module, "format_exception_only", "OO", type, value ? value : Py_None);
        PyObject *lines = PyObject_CallMethod(module, "format_exception", "OOO", type,
                                              value ? value : Py_None, traceback ? traceback : Py_None);
        if (empty != NULL && only != NULL) cause = PyUnicode_Join(empty, only);
        if (empty != NULL && lines != NULL) text = PyUnicode_Join(empty, lines);
        Py_XDECREF(empty);
        Py_XDECREF(only);
        Py_XDECREF(lines);
    }
    Py_XDECREF(module);
    PyErr_Clear(); /* anything formatting itself raised */
    const char *first = cause ? PyUnicode_AsUTF8(cause) : NULL;
    PyErr_Clear();
    const char *utf8 = text ? PyUnicode_AsUTF8(text) : NULL;
    PyErr_Clear();
    /* its first line that is not a location (a SyntaxError's "  File ..." lines come first) */
    while (first != NULL && first[0] == ' ') {
        const char *next = strchr(first, '\n');
        first = next ? next + 1 : NULL;
    }
    if (first == NULL || first[0] == '\0') first = "Python exception";
    int first_length = (int)strcspn(first, "\n");
    emitf(c, fmi2Error, "logStatusError", "%s: %.*s\nPython exception: %s", call, first_length, first,
          utf8 ? utf8 : "(no traceback)");
    Py_XDECREF(cause);
    Py_XDECREF(text);
    Py_XDECREF(type);
    Py_XDECREF(value);
    Py_XDECREF(traceback);
    return fmi2Error;
}

/* Hands the slave's queued LogMsg (status, category, msg) to the host and empties the queue. */
static void flush_log(const Component *c)
{
    if (c->log_queue == NULL || !PyList_Check(c->log_queue)) return;
    Py_ssize_t count = PyList_GET_SIZE(c->log_queue);
    for (Py_ssize_t i = 0; i < count; i++) {
        PyObject *entry = PyList_GET_ITEM(c->log_queue, i);
        PyObject *status = PyObject_GetAttrString(entry, "status");
        PyObject *category = PyObject_GetAttrString(entry, "category");
        PyObject *message = PyObject_GetAttrString(entry, "msg");
        PyObject *text = message ? PyObject_Str(message) : NULL;
        long level = status ? PyLong_AsLong(status) : fmi2Error;
        const char *category_text = category && PyUnicode_Check(category) ? PyUnicode_AsUTF8(category) : NULL;
        const char *message_text = text ? PyUnicode_AsUTF8(text) : NULL;
        if (level < fmi2OK || level > fmi2Pending) level = fmi2Error;
        PyErr_Clear();
        emit(c, (fmi2Status)level, category_text, message_text ? message_text : "(unreadable message)");
        Py_XDECREF(status);
        Py_XDECREF(category);
        Py_XDECREF(message);
        Py_XDECREF(text);
    }
    if (count > 0 && PyList_SetSlice(c->log_queue, 0, count, NULL) != 0) PyErr_Clear();
}

/* -- the interpreter ---------------------------------------------------------------------- */

static char *copy(const char *text);

static pthread_mutex_t start_lock = PTHREAD_MUTEX_INITIALIZER;
static char *standalone_home; /* set by the worker: the Python the FMU carries (resources/python) */

#define EXPORTED __attribute__((visibility("default")))

/* Run the Python the FMU carries, under `home`, instead of the build environment's: called
   by the worker process (worker.c) before its first fmi2Instantiate. */
EXPORTED void coflex_runtime_use_home(const char *home)
{
    free(standalone_home);
    standalone_home = copy(home);
}

/* 1 if the process' Python is the environment the FMU was built from (its sys.prefix), so
   that the FMU can run in process with that environment's packages; the loader asks before
   it chooses. 0 for any other interpreter or environment; the caller holds no GIL. */
EXPORTED int coflex_runtime_host_is_build_environment(void)
{
    if (!Py_IsInitialized()) return 0;
    PyGILState_STATE gil = PyGILState_Ensure();
    PyObject *prefix = PySys_GetObject("prefix"); /* borrowed */
    const char *text = prefix && PyUnicode_Check(prefix) ? PyUnicode_AsUTF8(prefix) : NULL;
    int same = text != NULL && strcmp(text, COFLEX_BUILD_PREFIX) == 0;
    PyErr_Clear();
    PyGILState_Release(gil);
    return same;
}

/* The FMU's own Python, as from its home alone: isolated (no environment variables, no
   user site-packages), its standard library and site-packages under `home`. */
static PyStatus start_standalone(void)
{
    PyConfig config;
    PyConfig_InitIsolatedConfig(&config);
    config.install_signal_handlers = 0;
    config.parse_argv = 0;
    config.site_import = 1;
    config.write_bytecode = 1;
    char program[4096];
    snprintf(program, sizeof program, "%s/bin/python" BUILT_FOR_VERSION, standalone_home);
    PyStatus status = PyConfig_SetBytesString(&config, &config.home, standalone_home);
    if (!PyStatus_Exception(status)) status = PyConfig_SetBytesString(&config, &config.program_name, program);
    if (!PyStatus_Exception(status)) status = Py_InitializeFromConfig(&config);
    PyConfig_Clear(&config);
    return status;
}

/* Starts the build environment's interpreter unless the process has one; 0 when ready, else
   -1 with the reason in `error`. An interpreter of another version is refused: this library
   was compiled against BUILT_FOR_VERSION's ABI. The interpreter is never finalized here. */
static int ensure_interpreter(char *error, size_t size)
{
    int result = 0;
    pthread_mutex_lock(&start_lock);
    if (Py_IsInitialized()) {
        const char *running = Py_GetVersion();
        size_t n = strlen(BUILT_FOR_VERSION);
        if (strncmp(running, BUILT_FOR_VERSION, n) != 0 || (running[n] != '.' && running[n] != ' ')) {
            snprintf(error, size, "the host runs Python %.20s; this FMU was built for Python " BUILT_FOR_VERSION
                     " (" COFLEX_PYTHON_EXECUTABLE "): rebuild it with `coflex build-fmus --python PATH`",
                     running);
            result = -1;
        }
    } else if (standalone_home != NULL) {
        PyStatus status = start_standalone();
        if (PyStatus_Exception(status)) {
            snprintf(error, size, "cannot start the FMU's own Python " BUILT_FOR_VERSION " in %s: %s", standalone_home,
                     status.err_msg ? status.err_msg : "unknown error");
            result = -1;
        } else {
            PyEval_SaveThread();
        }
    } else {
        PyConfig config;
        PyConfig_InitPythonConfig(&config);
        config.install_signal_handlers = 0; /* the host's signals stay the host's */
        config.parse_argv = 0;
        PyStatus status = PyConfig_SetBytesString(&config, &config.program_name, COFLEX_PYTHON_EXECUTABLE);
        if (!PyStatus_Exception(status)) {
            /* as the environment's own python: its pyvenv.cfg, its site-packages */
            status = PyConfig_SetBytesString(&config, &config.executable, COFLEX_PYTHON_EXECUTABLE);
        }
        if (!PyStatus_Exception(status)) status = Py_InitializeFromConfig(&config);
        PyConfig_Clear(&config);
        if (PyStatus_Exception(status)) {
            snprintf(error, size, "cannot start Python " BUILT_FOR_VERSION " as " COFLEX_PYTHON_EXECUTABLE ": %s",
                     status.err_msg ? status.err_msg : "unknown error");
            result = -1;
        } else {
            PyEval_SaveThread(); /* the GIL is taken per call, from whichever thread calls */
        }
    }
    pthread_mutex_unlock(&start_lock);
    return result;
}

static int python_alive(void)
{
#if PY_VERSION_HEX >= 0x030D0000
    return Py_IsInitialized() && !Py_IsFinalizing();
#else
    return Py_IsInitialized() && !_Py_IsFinalizing();
#endif
}

/* `path` on sys.path (at the front, or at the end), unless it is there already. */
static int add_to_path(const char *path, int front)
{
    PyObject *sys_path = PySys_GetObject("path"); /* borrowed */
    PyObject *entry = PyUnicode_DecodeFSDefault(path);
    if (sys_path == NULL || entry == NULL) {
        Py_XDECREF(entry);
        return -1;
    }
    int present = PySequence_Contains(sys_path, entry);
    int result = present < 0 ? -1 : 0;
    if (present == 0) result = front ? PyList_Insert(sys_path, 0, entry) : PyList_Append(sys_path, entry);
    Py_DECREF(entry);
    return result;
}

/* The build environment's site-packages after the host's own (for hosts that run Python
   already but not from that environment): the host's packages stay first. The FMU's own
   Python gets its site-packages by name: the site.py it carries may not add it (Debian's adds
   dist-packages folders instead). */
static int add_site_dirs(void)
{
    if (standalone_home != NULL) {
        char dir[4096];
        snprintf(dir, sizeof dir, "%s/lib/python" BUILT_FOR_VERSION "/site-packages", standalone_home);
        return add_to_path(dir, 0);
    }
    char dirs[] = COFLEX_SITE_DIRS;
    for (char *save = NULL, *dir = strtok_r(dirs, ":", &save); dir; dir = strtok_r(NULL, ":", &save)) {
        if (add_to_path(dir, 0) != 0) return -1;
    }
    return 0;
}

/* The Fmi2Slave subclass the slave module defines (the most derived one). */
static const char FIND_CLASS[] =
    "def find_slave_class(module_name):\n"
    "    import importlib\n"
    "    from pythonfmu import Fmi2Slave\n"
    "    module = importlib.import_module(module_name)\n"
    "    found = [v for v in vars(module).values() if isinstance(v, type) and issubclass(v, Fmi2Slave)\n"
    "             and v.__module__ == module.__name__]\n"
    "    if not found:\n"
    "        raise ImportError(f'{module_name} defines no pythonfmu Fmi2Slave class')\n"
    "    return max(found, key=lambda c: len(c.__mro__))\n";

static PyObject *find_slave_class(const char *module_name)
{
    static PyObject *finder = NULL; /* kept for the process' lifetime */
    if (finder == NULL) {
        PyObject *globals = PyDict_New();
        if (globals == NULL) return NULL;
        if (PyDict_SetItemString(globals, "__builtins__", PyEval_GetBuiltins()) != 0) {
            Py_DECREF(globals);
            return NULL;
        }
        PyObject *result = PyRun_String(FIND_CLASS, Py_file_input, globals, globals);
        Py_XDECREF(result);
        if (result != NULL) {
            finder = PyDict_GetItemString(globals, "find_slave_class"); /* borrowed */
            Py_XINCREF(finder);
        }
        Py_DECREF(globals);
        if (finder == NULL) return NULL;
    }
    return PyObject_CallFunction(finder, "s", module_name);
}

/* -- instances ------------------------------------------------------------------------------ */

static void free_strings(char **strings, size_t count)
{
    for (size_t i = 0; i < count; i++) free(strings[i]);
    free(strings);
}

static void free_component(Component *c)
{
    for (int d = 0; d < 2; d++) {
        for (int k = 0; k < 4; k++) free(c->last_refs[d][k].refs);
    }
    free(c->name);
    free(c->resources);
    free_strings(c->categories, c->category_count);
    free(c);
}

static char *copy(const char *text)
{
    char *result = malloc(strlen(text) + 1);
    if (result != NULL) strcpy(result, text);
    return result;
}

static int hex_value(char ch)
{
    if (ch >= '0' && ch <= '9') return ch - '0';
    if (ch >= 'a' && ch <= 'f') return ch - 'a' + 10;
    if (ch >= 'A' && ch <= 'F') return ch - 'A' + 10;
    return -1;
}

/* The local path of a file URI (file:///p, file:/p, file://localhost/p; %XX decoded), or of a
   plain path as some hosts pass. */
static char *uri_to_path(const char *uri)
{
    const char *path = uri;
    if (strncmp(path, "file://localhost/", 17) == 0) path += 16;
    else if (strncmp(path, "file:///", 8) == 0) path += 7;
    else if (strncmp(path, "file:/", 6) == 0) path += 5;
    char *result = malloc(strlen(path) + 1);
    if (result == NULL) return NULL;
    char *out = result;
    for (const char *p = path; *p; p++) {
        int high, low;
        if (p[0] == '%' && (high = hex_value(p[1])) >= 0 && (low = hex_value(p[2])) >= 0) {
            *out++ = (char)(high * 16 + low);
            p += 2;
        } else {
            *out++ = *p;
        }
    }
    *out = '\0';
    size_t n = strlen(result);
    while (n > 1 && result[n - 1] == '/') result[--n] = '\0';
    return result;
}

/* The slave module's name pythonfmu records in resources/slavemodule.txt. */
static int read_module_name(const char *resources, char *name, size_t size)
{
    char path[4096];
    snprintf(path, sizeof path, "%s/slavemodule.txt", resources);
    FILE *file = fopen(path, "r");
    if (file == NULL) return -1;
    int ok = fgets(name, (int)size, file) != NULL;
    fclose(file);
    if (!ok) return -1;
    name[strcspn(name, "\r\n")] = '\0';
    return name[0] ? 0 : -1;
}

/* A new slave of c->slave_class and its log queue (the GIL held); 0 or -1 (exception set). */
static int new_slave(Component *c)
{
    PyObject *arguments = PyTuple_New(0);
    PyObject *keywords = Py_BuildValue("{s:s,s:s,s:O}", "instance_name", c->name, "resources", c->resources,
                                       "visible", c->visible ? Py_True : Py_False);
    PyObject *slave = arguments && keywords ? PyObject_Call(c->slave_class, arguments, keywords) : NULL;
    Py_XDECREF(arguments);
    Py_XDECREF(keywords);
    if (slave == NULL) return -1;
    PyObject *queue = PyObject_CallMethod(slave, "_get_log_queue", NULL);
    if (queue == NULL) {
        Py_DECREF(slave);
        return -1;
    }
    Py_XSETREF(c->slave, slave);
    Py_XSETREF(c->log_queue, queue);
    return 0;
}

fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String fmuGUID,
                              fmi2String fmuResourceLocation, const fmi2CallbackFunctions *functions,
                              fmi2Boolean visible, fmi2Boolean loggingOn)
{
    (void)fmuGUID; /* pythonfmu's slaves make a new GUID per instance: nothing to check against */
    Component *c = calloc(1, sizeof *c);
    if (c == NULL) return NULL;
    if (functions != NULL) c->callbacks = *functions;
    c->name = copy(instanceName ? instanceName : "");
    c->resources = fmuResourceLocation ? uri_to_path(fmuResourceLocation) : NULL;
    c->visible = visible == fmi2True;
    c->logging_on = loggingOn == fmi2True;
    c->last_successful_time = 0.0;
    if (c->name == NULL) {
        free_component(c);
        return NULL;
    }
    if (fmuType != fmi2CoSimulation) {
        emit(c, fmi2Error, "logStatusError", "fmi2Instantiate: this FMU supports co-simulation only");
        free_component(c);
        return NULL;
    }
    if (c->resources == NULL) {
        emit(c, fmi2Error, "logStatusError", "fmi2Instantiate: no fmuResourceLocation given");
        free_component(c);
        return NULL;
    }
    char message[1024], module_name[512];
    if (read_module_name(c->resources, module_name, sizeof module_name) != 0) {
        emitf(c, fmi2Error, "logStatusError", "fmi2Instantiate: cannot read %s/slavemodule.txt", c->resources);
        free_component(c);
        return NULL;
    }
    if (ensure_interpreter(message, sizeof message) != 0) {
        emitf(c, fmi2Fatal, "logStatusFatal", "fmi2Instantiate: %s", message);
        free_component(c);
        return NULL;
    }
    PyGILState_STATE gil = PyGILState_Ensure();
    int failed = add_to_path(c->resources, 1) != 0 || add_site_dirs() != 0;
    if (!failed) {
        c->slave_class = find_slave_class(module_name);
        failed = c->slave_class == NULL || new_slave(c) != 0;
    }
    if (failed) {
        python_error(c, "fmi2Instantiate");
        Py_CLEAR(c->slave_class);
        PyGILState_Release(gil);
        free_component(c);
        return NULL;
    }
    flush_log(c);
    PyGILState_Release(gil);
    return c;
}

void fmi2FreeInstance(fmi2Component component)
{
    Component *c = component;
    if (c == NULL) return;
    if (python_alive()) {
        PyGILState_STATE gil = PyGILState_Ensure();
        flush_log(c);
        Py_CLEAR(c->string_values);
        for (int d = 0; d < 2; d++) {
            for (int k = 0; k < 4; k++) Py_CLEAR(c->last_refs[d][k].tuple);
        }
        Py_CLEAR(c->log_queue);
        Py_CLEAR(c->slave);
        Py_CLEAR(c->slave_class);
        PyGILState_Release(gil);
    } /* else the interpreter is gone (or going) with every object in it */
    free_component(c);
}

const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }

const char *fmi2GetVersion(void) { return fmi2Version; }

fmi2Status fmi2SetDebugLogging(fmi2Component component, fmi2Boolean loggingOn, size_t nCategories,
                               const fmi2String categories[])
{
    Component *c = component;
    if (c == NULL) return fmi2Error;
    char **copies = nCategories ? calloc(nCategories, sizeof *copies) : NULL;
    if (nCategories && copies == NULL) return fmi2Error;
    for (size_t i = 0; i < nCategories; i++) {
        copies[i] = copy(categories[i] ? categories[i] : "");
        if (copies[i] == NULL) {
            free_strings(copies, nCategories);
            return fmi2Error;
        }
    }
    free_strings(c->categories, c->category_count);
    c->categories = copies;
    c->category_count = nCategories;
    c->logging_on = loggingOn == fmi2True;
    return fmi2OK;
}

/* -- calls into the slave ------------------------------------------------------------------- */

/* `result` of a call that returns nothing of interest: fmi2OK, or the exception logged. */
static fmi2Status finish(Component *c, PyObject *result, const char *call)
{
    fmi2Status status = result ? fmi2OK : python_error(c, call);
    Py_XDECREF(result);
    flush_log(c);
    return status;
}

#define WITH_SLAVE(c, component)      \
    Component *c = component;         \
    if (c == NULL || c->slave == NULL) \
        return fmi2Error;

fmi2Status fmi2SetupExperiment(fmi2Component component, fmi2Boolean toleranceDefined, fmi2Real tolerance,
                               fmi2Real startTime, fmi2Boolean stopTimeDefined, fmi2Real stopTime)
{
    WITH_SLAVE(c, component)
    PyGILState_STATE gil = PyGILState_Ensure();
    PyObject *stop = stopTimeDefined ? PyFloat_FromDouble(stopTime) : Py_NewRef(Py_None);
    PyObject *tol = toleranceDefined ? PyFloat_FromDouble(tolerance) : Py_NewRef(Py_None);
    PyObject *result = stop && tol ? PyObject_CallMethod(c->slave, "setup_experiment", "dOO", startTime, stop, tol)
                                   : NULL;
    Py_XDECREF(stop);
    Py_XDECREF(tol);
    c->last_successful_time = startTime;
    fmi2Status status = finish(c, result, "fmi2SetupExperiment");
    PyGILState_Release(gil);
    return status;
}

static fmi2Status call_no_arguments(fmi2Component component, const char *method, const char *call)
{
    WITH_SLAVE(c, component)
    PyGILState_STATE gil = PyGILState_Ensure();
    fmi2Status status = finish(c, PyObject_CallMethod(c->slave, method, NULL), call);
    PyGILState_Release(gil);
    return status;
}

fmi2Status fmi2EnterInitializationMode(fmi2Component c)
{
    return call_no_arguments(c, "enter_initialization_mode", "fmi2EnterInitializationMode");
}

fmi2Status fmi2ExitInitializationMode(fmi2Component c)
{
    return call_no_arguments(c, "exit_initialization_mode", "fmi2ExitInitializationMode");
}

fmi2Status fmi2Terminate(fmi2Component c) { return call_no_arguments(c, "terminate", "fmi2Terminate"); }

fmi2Status fmi2Reset(fmi2Component component)
{
    WITH_SLAVE(c, component)
    PyGILState_STATE gil = PyGILState_Ensure();
    fmi2Status status = new_slave(c) == 0 ? fmi2OK : python_error(c, "fmi2Reset");
    c->wants_to_terminate = 0;
    flush_log(c);
    PyGILState_Release(gil);
    return status;
}

/* -- calls into the slave ------------------------------------------------------------------- */

/* The slave's methods the communication steps call, by interned name (made under the GIL at
   the first call): a vectorcall on them makes no argument tuple and no bound method. */
enum { DO_STEP, GET_REAL, GET_INTEGER, GET_BOOLEAN, GET_STRING, SET_REAL, SET_INTEGER, SET_BOOLEAN, SET_STRING,
       METHOD_COUNT };
static const char *const METHOD_NAMES[METHOD_COUNT] = {"do_step", "get_real", "get_integer", "get_boolean",
                                                       "get_string", "set_real", "set_integer", "set_boolean",
                                                       "set_string"};
static PyObject *method_names[METHOD_COUNT];

/* slave.<method>(first[, second]), taking the references to `first` and `second` (either may be
   NULL: a failed conversion, reported as the Python error it set); NULL with the error set. */
static PyObject *call_method(PyObject *slave, int method, PyObject *first, PyObject *second)
{
    PyObject *result = NULL;
    int pair = method == DO_STEP || method >= SET_REAL;
    if (method_names[method] == NULL) method_names[method] = PyUnicode_InternFromString(METHOD_NAMES[method]);
    if (method_names[method] != NULL && first != NULL && (second != NULL || !pair)) {
        PyObject *args[3] = {slave, first, second};
        size_t count = second != NULL ? 3 : 2;
        result = PyObject_VectorcallMethod(method_names[method], args, count | PY_VECTORCALL_ARGUMENTS_OFFSET, NULL);
    }
    Py_XDECREF(first);
    Py_XDECREF(second);
    return result;
}

fmi2Status fmi2DoStep(fmi2Component component, fmi2Real currentCommunicationPoint,
                      fmi2Real communicationStepSize, fmi2Boolean noSetFMUStatePriorToCurrentPoint)
{
    (void)noSetFMUStatePriorToCurrentPoint;
    WITH_SLAVE(c, component)
    PyGILState_STATE gil = PyGILState_Ensure();
    fmi2Status status;
    PyObject *result = call_method(c->slave, DO_STEP, PyFloat_FromDouble(currentCommunicationPoint),
                                   PyFloat_FromDouble(communicationStepSize));
    int done = result ? PyObject_IsTrue(result) : -1;
    Py_XDECREF(result);
    if (done < 0) {
        status = python_error(c, "fmi2DoStep");
    } else if (done) {
        c->last_successful_time = currentCommunicationPoint + communicationStepSize;
        status = fmi2OK;
    } else { /* the slave refused the step (pythonfmu's convention): it asks to terminate */
        c->wants_to_terminate = 1;
        status = fmi2Discard;
    }
    flush_log(c);
    PyGILState_Release(gil);
    return status;
}

/* -- variables --------------------------------------------------------------------------------- */

/* The value references as a tuple of ints (a new reference): the one of the last call in `last`
   where they are the same, else a new one, then kept there. */
static PyObject *reference_tuple(References *last, const fmi2ValueReference vr[], size_t nvr)
{
    if (last->tuple != NULL && last->count == nvr && memcmp(last->refs, vr, nvr * sizeof *vr) == 0) {
        return Py_NewRef(last->tuple);
    }
    PyObject *tuple = PyTuple_New((Py_ssize_t)nvr);
    for (size_t i = 0; tuple != NULL && i < nvr; i++) {
        PyObject *item = PyLong_FromUnsignedLong(vr[i]);
        if (item == NULL) Py_CLEAR(tuple);
        else PyTuple_SET_ITEM(tuple, (Py_ssize_t)i, item);
    }
    fmi2ValueReference *kept = tuple ? malloc(nvr * sizeof *vr) : NULL;
    if (kept != NULL) { /* else not kept: the next call builds its tuple again */
        memcpy(kept, vr, nvr * sizeof *vr);
        free(last->refs);
        last->refs = kept;
        last->count = nvr;
        Py_XSETREF(last->tuple, Py_NewRef(tuple));
    }
    return tuple;
}

typedef enum { REAL, INTEGER, BOOLEAN, STRING } Kind;
static const char *const GET_CALLS[] = {"fmi2GetReal", "fmi2GetInteger", "fmi2GetBoolean", "fmi2GetString"};
static const char *const SET_CALLS[] = {"fmi2SetReal", "fmi2SetInteger", "fmi2SetBoolean", "fmi2SetString"};

/* 1 if `object` is a contiguous buffer of exactly `n` doubles (a numpy float64 vector), copied
   into `values`; else 0 with no exception set (the caller reads it as a sequence). */
static int copy_doubles(PyObject *object, fmi2Real *values, size_t n)
{
    if (!PyObject_CheckBuffer(object)) return 0;
    Py_buffer view;
    if (PyObject_GetBuffer(object, &view, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) != 0) {
        PyErr_Clear();
        return 0;
    }
    int fits = view.itemsize == sizeof(double) && view.format != NULL && strcmp(view.format, "d") == 0 &&
               (size_t)view.len == n * sizeof(double);
    if (fits) memcpy(values, view.buf, n * sizeof(double));
    PyBuffer_Release(&view);
    return fits;
}

/* values[i] from the slave's getter: one call for all `nvr` references. */
static fmi2Status get_values(fmi2Component component, Kind kind, const fmi2ValueReference vr[], size_t nvr,
                             void *values)
{
    WITH_SLAVE(c, component)
    if (nvr == 0) return fmi2OK;
    PyGILState_STATE gil = PyGILState_Ensure();
    fmi2Status status = fmi2OK;
    PyObject *result = call_method(c->slave, GET_REAL + (int)kind, reference_tuple(&c->last_refs[0][kind], vr, nvr),
                                   NULL);
    if (kind == REAL && result != NULL && copy_doubles(result, values, nvr)) { /* a float64 array */
        Py_DECREF(result);
        flush_log(c);
        PyGILState_Release(gil);
        return fmi2OK;
    }
    PyObject *sequence = result ? PySequence_Fast(result, "the getter must return a sequence") : NULL;
    PyObject *strings = kind == STRING && sequence ? PyList_New((Py_ssize_t)nvr) : NULL;
    if (sequence == NULL || (kind == STRING && strings == NULL)) {
        status = python_error(c, GET_CALLS[kind]);
    } else if ((size_t)PySequence_Fast_GET_SIZE(sequence) != nvr) {
        emitf(c, fmi2Error, "logStatusError", "%s: %s returned %zd values for %zu value references",
              GET_CALLS[kind], METHOD_NAMES[GET_REAL + kind], PySequence_Fast_GET_SIZE(sequence), nvr);
        status = fmi2Error;
    } else {
        PyObject **items = PySequence_Fast_ITEMS(sequence);
        for (size_t i = 0; i < nvr && status == fmi2OK; i++) {
            if (kind == REAL) {
                ((fmi2Real *)values)[i] = PyFloat_AsDouble(items[i]);
            } else if (kind == INTEGER) {
                ((fmi2Integer *)values)[i] = (fmi2Integer)PyLong_AsLong(items[i]);
            } else if (kind == BOOLEAN) {
                int truth = PyObject_IsTrue(items[i]);
                ((fmi2Boolean *)values)[i] = truth > 0 ? fmi2True : fmi2False;
            } else {
                PyObject *text = PyObject_Str(items[i]);
                PyObject *encoded = text ? PyUnicode_AsUTF8String(text) : NULL;
                Py_XDECREF(text);
                if (encoded != NULL) {
                    PyList_SET_ITEM(strings, (Py_ssize_t)i, encoded);
                    ((fmi2String *)values)[i] = PyBytes_AS_STRING(encoded);
                }
            }
            if (PyErr_Occurred()) status = python_error(c, GET_CALLS[kind]);
        }
    }
    if (kind == STRING && status == fmi2OK) { /* valid until the next fmi2GetString */
        Py_XSETREF(c->string_values, strings);
        strings = NULL;
    }
    Py_XDECREF(strings);
    Py_XDECREF(sequence);
    Py_XDECREF(result);
    flush_log(c);
    PyGILState_Release(gil);
    return status;
}

static PyObject *value_list(Kind kind, const void *values, size_t nvr)
{
    PyObject *list = PyList_New((Py_ssize_t)nvr);
    for (size_t i = 0; list != NULL && i < nvr; i++) {
        PyObject *item;
        if (kind == REAL) item = PyFloat_FromDouble(((const fmi2Real *)values)[i]);
        else if (kind == INTEGER) item = PyLong_FromLong(((const fmi2Integer *)values)[i]);
        else if (kind == BOOLEAN) item = PyBool_FromLong(((const fmi2Boolean *)values)[i] != fmi2False);
        else {
            const char *text = ((const fmi2String *)values)[i];
            item = PyUnicode_FromString(text ? text : "");
        }
        if (item == NULL) Py_CLEAR(list);
        else PyList_SET_ITEM(list, (Py_ssize_t)i, item);
    }
    return list;
}

/* The host's `nvr` doubles at `values` as a float64 memoryview over a copy the view owns (a new
   reference): a slave may keep it, or arrays made from it, without reading the host's memory. */
static PyObject *real_view(const void *values, size_t nvr)
{
    static PyObject *cast_name, *format;
    if (cast_name == NULL) cast_name = PyUnicode_InternFromString("cast");
    if (format == NULL) format = PyUnicode_InternFromString("d");
    if (cast_name == NULL || format == NULL) return NULL;
    PyObject *copy = PyByteArray_FromStringAndSize((const char *)values, (Py_ssize_t)(nvr * sizeof(fmi2Real)));
    PyObject *bytes = copy ? PyMemoryView_FromObject(copy) : NULL;
    Py_XDECREF(copy); /* the views keep it */
    PyObject *args[2] = {bytes, format};
    PyObject *doubles = bytes ? PyObject_VectorcallMethod(cast_name, args, 2, NULL) : NULL;
    Py_XDECREF(bytes);
    return doubles;
}

static fmi2Status set_values(fmi2Component component, Kind kind, const fmi2ValueReference vr[], size_t nvr,
                             const void *values)
{
    WITH_SLAVE(c, component)
    if (nvr == 0) return fmi2OK;
    PyGILState_STATE gil = PyGILState_Ensure();
    PyObject *refs = reference_tuple(&c->last_refs[1][kind], vr, nvr);
    PyObject *given = refs == NULL ? NULL : kind == REAL ? real_view(values, nvr) : value_list(kind, values, nvr);
    PyObject *result = call_method(c->slave, SET_REAL + (int)kind, refs, given);
    fmi2Status status = finish(c, result, SET_CALLS[kind]);
    PyGILState_Release(gil);
    return status;
}

fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Real value[])
{
    return get_values(c, REAL, vr, nvr, value);
}

fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Integer value[])
{
    return get_values(c, INTEGER, vr, nvr, value);
}

fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Boolean value[])
{
    return get_values(c, BOOLEAN, vr, nvr, value);
}

fmi2Status fmi2GetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2String value[])
{
    return get_values(c, STRING, vr, nvr, value);
}

fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Real value[])
{
    return set_values(c, REAL, vr, nvr, value);
}

fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Integer value[])
{
    return set_values(c, INTEGER, vr, nvr, value);
}

fmi2Status fmi2SetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Boolean value[])
{
    return set_values(c, BOOLEAN, vr, nvr, value);
}

fmi2Status fmi2SetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2String value[])
{
    return set_values(c, STRING, vr, nvr, value);
}

/* -- FMU state: the slave's own state object, one reference owned by each fmi2FMUstate --------- */

fmi2Status fmi2GetFMUstate(fmi2Component component, fmi2FMUstate *state)
{
    WITH_SLAVE(c, component)
    if (state == NULL) return fmi2Error;
    PyGILState_STATE gil = PyGILState_Ensure();
    PyObject *snapshot = PyObject_CallMethod(c->slave, "_get_fmu_state", NULL);
    fmi2Status status = snapshot ? fmi2OK : python_error(c, "fmi2GetFMUstate");
    if (snapshot != NULL) {
        Py_XDECREF((PyObject *)*state); /* a state given back to be overwritten */
        *state = snapshot;
    }
    flush_log(c);
    PyGILState_Release(gil);
    return status;
}

fmi2Status fmi2SetFMUstate(fmi2Component component, fmi2FMUstate state)
{
    WITH_SLAVE(c, component)
    if (state == NULL) return fmi2Error;
    PyGILState_STATE gil = PyGILState_Ensure();
    PyObject *result = PyObject_CallMethod(c->slave, "_set_fmu_state", "O", (PyObject *)state);
    fmi2Status status = finish(c, result, "fmi2SetFMUstate");
    PyGILState_Release(gil);
    return status;
}

fmi2Status fmi2FreeFMUstate(fmi2Component component, fmi2FMUstate *state)
{
    (void)component;
    if (state == NULL || *state == NULL) return fmi2OK;
    if (python_alive()) {
        PyGILState_STATE gil = PyGILState_Ensure();
        Py_DECREF((PyObject *)*state);
        PyGILState_Release(gil);
    }
    *state = NULL;
    return fmi2OK;
}

/* The state as bytes, by the slave class' _fmu_state_to_bytes; a new reference or NULL. */
static PyObject *state_bytes(Component *c, fmi2FMUstate state)
{
    PyObject *bytes = PyObject_CallMethod(c->slave, "_fmu_state_to_bytes", "O", (PyObject *)state);
    if (bytes != NULL && !PyBytes_Check(bytes)) {
        Py_DECREF(bytes);
        PyErr_SetString(PyExc_TypeError, "_fmu_state_to_bytes must return bytes");
        return NULL;
    }
    return bytes;
}

fmi2Status fmi2SerializedFMUstateSize(fmi2Component component, fmi2FMUstate state, size_t *size)
{
    WITH_SLAVE(c, component)
    if (state == NULL || size == NULL) return fmi2Error;
    PyGILState_STATE gil = PyGILState_Ensure();
    PyObject *bytes = state_bytes(c, state);
    fmi2Status status = bytes ? fmi2OK : python_error(c, "fmi2SerializedFMUstateSize");
    if (bytes != NULL) *size = (size_t)PyBytes_GET_SIZE(bytes);
    Py_XDECREF(bytes);
    PyGILState_Release(gil);
    return status;
}

fmi2Status fmi2SerializeFMUstate(fmi2Component component, fmi2FMUstate state, fmi2Byte serialized[], size_t size)
{
    WITH_SLAVE(c, component)
    if (state == NULL || serialized == NULL) return fmi2Error;
    PyGILState_STATE gil = PyGILState_Ensure();
    PyObject *bytes = state_bytes(c, state);
    fmi2Status status = bytes ? fmi2OK : python_error(c, "fmi2SerializeFMUstate");
    if (bytes != NULL && (size_t)PyBytes_GET_SIZE(bytes) != size) {
        emitf(c, fmi2Error, "logStatusError", "fmi2SerializeFMUstate: the state has %zd bytes, the buffer %zu",
              PyBytes_GET_SIZE(bytes), size);
        status = fmi2Error;
    } else if (bytes != NULL) {
        memcpy(serialized, PyBytes_AS_STRING(bytes), size);
    }
    Py_XDECREF(bytes);
    PyGILState_Release(gil);
    return status;
}

fmi2Status fmi2DeSerializeFMUstate(fmi2Component component, const fmi2Byte serialized[], size_t size,
                                   fmi2FMUstate *state)
{
    WITH_SLAVE(c, component)
    if (state == NULL || (serialized == NULL && size > 0)) return fmi2Error;
    PyGILState_STATE gil = PyGILState_Ensure();
    PyObject *bytes = PyBytes_FromStringAndSize(serialized, (Py_ssize_t)size);
    PyObject *snapshot = bytes ? PyObject_CallMethod(c->slave, "_fmu_state_from_bytes", "O", bytes) : NULL;
    Py_XDECREF(bytes);
    fmi2Status status = snapshot ? fmi2OK : python_error(c, "fmi2DeSerializeFMUstate");
    if (snapshot != NULL) {
        Py_XDECREF((PyObject *)*state);
        *state = snapshot;
    }
    PyGILState_Release(gil);
    return status;
}

/* -- what these FMUs do not offer (their model description says so) ---------------------------- */

static fmi2Status unsupported(fmi2Component component, const char *call)
{
    Component *c = component;
    if (c != NULL) emitf(c, fmi2Error, "logStatusError", "%s is not supported by this FMU", call);
    return fmi2Error;
}

fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference vUnknown_ref[], size_t nUnknown,
                                        const fmi2ValueReference vKnown_ref[], size_t nKnown,
                                        const fmi2Real dvKnown[], fmi2Real dvUnknown[])
{
    (void)vUnknown_ref, (void)nUnknown, (void)vKnown_ref, (void)nKnown, (void)dvKnown, (void)dvUnknown;
    return unsupported(c, "fmi2GetDirectionalDerivative");
}

fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                       const fmi2Integer order[], const fmi2Real value[])
{
    (void)vr, (void)nvr, (void)order, (void)value;
    return unsupported(c, "fmi2SetRealInputDerivatives");
}

fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                        const fmi2Integer order[], fmi2Real value[])
{
    (void)vr, (void)nvr, (void)order, (void)value;
    return unsupported(c, "fmi2GetRealOutputDerivatives");
}

fmi2Status fmi2CancelStep(fmi2Component c) { return unsupported(c, "fmi2CancelStep"); }

/* -- status inquiries: doStep is synchronous, so only these two have an answer --------------- */

fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind s, fmi2Status *value)
{
    (void)s, (void)value;
    return unsupported(c, "fmi2GetStatus (doStep never returns fmi2Pending)");
}

fmi2Status fmi2GetRealStatus(fmi2Component component, const fmi2StatusKind s, fmi2Real *value)
{
    Component *c = component;
    if (c == NULL || value == NULL || s != fmi2LastSuccessfulTime) return fmi2Discard;
    *value = c->last_successful_time;
    return fmi2OK;
}

fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind s, fmi2Integer *value)
{
    (void)c, (void)s, (void)value;
    return fmi2Discard;
}

fmi2Status fmi2GetBooleanStatus(fmi2Component component, const fmi2StatusKind s, fmi2Boolean *value)
{
    Component *c = component;
    if (c == NULL || value == NULL || s != fmi2Terminated) return fmi2Discard;
    *value = c->wants_to_terminate ? fmi2True : fmi2False;
    return fmi2OK;
}

fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind s, fmi2String *value)
{
    (void)c, (void)s, (void)value;
    return fmi2Discard;
}
