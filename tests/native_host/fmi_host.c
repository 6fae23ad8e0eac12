/*
 * fmi_host: a minimal native FMI 2.0 co-simulation host (C, libc and libdl only), loading
 * FMUs the way native FMI tools do, so that a test can run the project's FMUs in a process
 * without Python and compare the results with the Python master's Jacobi algorithm.
 *
 * Usage: fmi_host PLAN OUT_PREFIX   (writes OUT_PREFIX.<repeat>.csv)
 * PLAN: one statement per line, whitespace-separated fields; a field starting with '#'
 * starts a comment to the end of the line:
 *   fmu <name> <unzipdir> <modelIdentifier> <guid>
 *   param <fmu-name> real|integer|boolean <valueReference> <value>
 *   output <fmu-name> <valueReference>          Real outputs recorded, in CSV column order
 *   connect <from-fmu> <from-vr> <to-fmu> <to-vr>   Real output -> Real input (output listed)
 *   run <start_time> <step_size> <number_of_steps> <repeats>
 * Exit status: 0 success, 1 an FMI call failed, 2 usage or plan error, 3 an FMU library
 * could not be loaded, 4 out of memory or an output file error.
 * Libraries are loaded RTLD_NOW | RTLD_LOCAL, as FMI tools built on FMIL load them: an FMU
 * must bring whatever it needs (coflex's bring their Python) without help from the host.
 */
#define _POSIX_C_SOURCE 200809L

#include <dlfcn.h>
#include <errno.h>
#include <limits.h>
#include <math.h>
#include <stdarg.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <unistd.h>

#include "fmi2FunctionTypes.h"

enum { EXIT_FMI = 1, EXIT_PLAN = 2, EXIT_LOAD = 3, EXIT_SYSTEM = 4 };

typedef struct {
    fmi2InstantiateTYPE *instantiate;
    fmi2FreeInstanceTYPE *free_instance;
    fmi2SetupExperimentTYPE *setup_experiment;
    fmi2EnterInitializationModeTYPE *enter_initialization_mode;
    fmi2ExitInitializationModeTYPE *exit_initialization_mode;
    fmi2TerminateTYPE *terminate;
    fmi2GetRealTYPE *get_real;
    fmi2SetRealTYPE *set_real;
    fmi2SetIntegerTYPE *set_integer;
    fmi2SetBooleanTYPE *set_boolean;
    fmi2DoStepTYPE *do_step;
} Api;

/* The inputs of one target fed by one source FMU: set with one fmi2SetReal. */
typedef struct {
    size_t target;
    size_t count, inputs_capacity, positions_capacity;
    fmi2ValueReference *inputs;
    size_t *positions; /* in the source's output_values */
    fmi2Real *values;
} Route;

typedef struct {
    char *name, *unzipdir, *model_identifier, *guid, *resource_uri;
    unsigned long line;
    void *library;
    Api api;
    fmi2Component component;
    int fatal; /* FMI 2.0 allows no call at all after fmi2Fatal, fmi2FreeInstance included */
    size_t n_outputs, refs_capacity, columns_capacity;
    fmi2ValueReference *output_refs;
    size_t *output_columns;
    fmi2Real *output_values;
    size_t n_routes, routes_capacity;
    Route *routes;
} Fmu;

typedef enum { PARAM_REAL, PARAM_INTEGER, PARAM_BOOLEAN } ParamType;

typedef struct {
    char *fmu_name;
    size_t fmu;
    unsigned long line;
    ParamType type;
    fmi2ValueReference ref;
    fmi2Real real;
    fmi2Integer integer;
    fmi2Boolean boolean;
} Param;

typedef struct {
    char *fmu_name;
    size_t fmu;
    unsigned long line;
    fmi2ValueReference ref;
} Output;

typedef struct {
    char *from_name, *to_name, *from_token;
    size_t from, to;
    unsigned long line;
    fmi2ValueReference from_ref, to_ref;
} Connection;

typedef struct {
    const char *path;
    Fmu *fmus;
    size_t n_fmus, fmus_capacity;
    Param *params;
    size_t n_params, params_capacity;
    Output *outputs;
    size_t n_outputs, outputs_capacity;
    Connection *connections;
    size_t n_connections, connections_capacity;
    int have_run;
    double start_time, step_size;
    unsigned long long steps, repeats;
} Plan;

/* What die() releases: the instances alive and the result file being written. */
static Plan *live_plan;
static FILE *live_csv;

static void die(int code)
{
    if (live_plan != NULL) {
        for (size_t i = 0; i < live_plan->n_fmus; i++) {
            Fmu *fmu = &live_plan->fmus[i];
            if (fmu->component != NULL && !fmu->fatal)
                fmu->api.free_instance(fmu->component);
            fmu->component = NULL;
        }
    }
    if (live_csv != NULL)
        fclose(live_csv);
    exit(code);
}

static void out_of_memory(void)
{
    fputs("fmi_host: out of memory\n", stderr);
    die(EXIT_SYSTEM);
}

static void *allocate(size_t count, size_t size)
{
    if (count == 0)
        count = 1; /* never a NULL array handed to an FMU */
    if (count > SIZE_MAX / size)
        out_of_memory();
    void *memory = malloc(count * size);
    if (memory == NULL)
        out_of_memory();
    return memory;
}

/* array with room for element [count], capacity doubled as needed */
static void *grow(void *array, size_t *capacity, size_t count, size_t size)
{
    if (count < *capacity)
        return array;
    size_t wanted = *capacity ? 2 * *capacity : 8;
    if (wanted < *capacity || wanted > SIZE_MAX / size)
        out_of_memory();
    void *memory = realloc(array, wanted * size);
    if (memory == NULL)
        out_of_memory();
    *capacity = wanted;
    return memory;
}

#define GROW(array, count, capacity) ((array) = grow((array), &(capacity), (count), sizeof *(array)))

static char *copy(const char *text)
{
    size_t size = strlen(text) + 1;
    char *result = allocate(size, 1);
    memcpy(result, text, size);
    return result;
}

static char *format(const char *pattern, ...)
{
    va_list args, again;
    va_start(args, pattern);
    va_copy(again, args);
    int length = vsnprintf(NULL, 0, pattern, args);
    va_end(args);
    if (length < 0) {
        va_end(again);
        out_of_memory();
    }
    char *text = allocate((size_t)length + 1, 1);
    vsnprintf(text, (size_t)length + 1, pattern, again);
    va_end(again);
    return text;
}

static const char *status_name(fmi2Status status)
{
    switch (status) {
    case fmi2OK: return "OK";
    case fmi2Warning: return "Warning";
    case fmi2Discard: return "Discard";
    case fmi2Error: return "Error";
    case fmi2Fatal: return "Fatal";
    case fmi2Pending: return "Pending";
    }
    return "unknown status";
}

static void log_message(fmi2ComponentEnvironment environment, fmi2String instance, fmi2Status status,
                        fmi2String category, fmi2String message, ...)
{
    (void)environment;
    fprintf(stderr, "[%s] %s", instance != NULL ? instance : "?", status_name(status));
    if (category != NULL && category[0] != '\0')
        fprintf(stderr, " %s", category);
    fputs(": ", stderr);
    if (message != NULL) {
        va_list args;
        va_start(args, message);
        vfprintf(stderr, message, args);
        va_end(args);
    }
    fputc('\n', stderr);
}

static fmi2CallbackFunctions callbacks = {log_message, calloc, free, NULL, NULL};

/* ---- the plan ------------------------------------------------------------------------ */

static const Plan *error_plan;
static unsigned long error_line;

static void plan_error(const char *pattern, ...)
{
    va_list args;
    va_start(args, pattern);
    fprintf(stderr, "fmi_host: %s:%lu: ", error_plan->path, error_line);
    vfprintf(stderr, pattern, args);
    fputc('\n', stderr);
    va_end(args);
    exit(EXIT_PLAN);
}

static void expect_fields(char **tokens, size_t count, size_t wanted, const char *usage)
{
    if (count < wanted)
        plan_error("missing field after '%s' (expected: %s)", tokens[count - 1], usage);
    if (count > wanted)
        plan_error("unexpected field '%s' (expected: %s)", tokens[wanted], usage);
}

static int is_digit(char c)
{
    return c >= '0' && c <= '9';
}

static fmi2Real parse_real(const char *token, const char *what)
{
    char *end;
    errno = 0;
    double value = strtod(token, &end);
    if (end == token || *end != '\0' || (errno == ERANGE && (value == HUGE_VAL || value == -HUGE_VAL)))
        plan_error("bad %s '%s'", what, token);
    return value;
}

static fmi2Real parse_finite(const char *token, const char *what)
{
    double value = parse_real(token, what);
    if (!isfinite(value))
        plan_error("bad %s '%s' (not finite)", what, token);
    return value;
}

static unsigned long long parse_count(const char *token, const char *what, unsigned long long max)
{
    if (!is_digit(token[0]))
        plan_error("bad %s '%s'", what, token);
    char *end;
    errno = 0;
    unsigned long long value = strtoull(token, &end, 10);
    if (*end != '\0' || errno == ERANGE || value > max)
        plan_error("bad %s '%s'", what, token);
    return value;
}

static fmi2ValueReference parse_reference(const char *token)
{
    return (fmi2ValueReference)parse_count(token, "value reference", UINT_MAX);
}

static fmi2Integer parse_integer(const char *token)
{
    char *end;
    errno = 0;
    long value = strtol(token, &end, 10);
    if (end == token || *end != '\0' || errno == ERANGE || value < INT_MIN || value > INT_MAX)
        plan_error("bad integer '%s'", token);
    return (fmi2Integer)value;
}

static int same_ignoring_case(const char *a, const char *b)
{
    for (; *a != '\0' && *b != '\0'; a++, b++) {
        char x = (*a >= 'A' && *a <= 'Z') ? (char)(*a - 'A' + 'a') : *a;
        char y = (*b >= 'A' && *b <= 'Z') ? (char)(*b - 'A' + 'a') : *b;
        if (x != y)
            return 0;
    }
    return *a == *b;
}

static fmi2Boolean parse_boolean(const char *token)
{
    if (strcmp(token, "1") == 0 || same_ignoring_case(token, "true"))
        return fmi2True;
    if (strcmp(token, "0") == 0 || same_ignoring_case(token, "false"))
        return fmi2False;
    plan_error("bad boolean '%s' (expected 0, 1, true or false)", token);
    return fmi2False;
}

static size_t find_fmu(const Plan *plan, const char *name)
{
    for (size_t i = 0; i < plan->n_fmus; i++)
        if (strcmp(plan->fmus[i].name, name) == 0)
            return i;
    return SIZE_MAX;
}

static size_t resolve_fmu(const Plan *plan, const char *name, unsigned long line)
{
    size_t index = find_fmu(plan, name);
    if (index == SIZE_MAX) {
        error_line = line;
        plan_error("unknown fmu '%s'", name);
    }
    return index;
}

static void parse_statement(Plan *plan, char **t, size_t n)
{
    if (strcmp(t[0], "fmu") == 0) {
        expect_fields(t, n, 5, "fmu <name> <unzipdir> <modelIdentifier> <guid>");
        if (find_fmu(plan, t[1]) != SIZE_MAX)
            plan_error("duplicate fmu '%s'", t[1]);
        GROW(plan->fmus, plan->n_fmus, plan->fmus_capacity);
        Fmu *fmu = &plan->fmus[plan->n_fmus++];
        memset(fmu, 0, sizeof *fmu);
        fmu->name = copy(t[1]);
        fmu->unzipdir = copy(t[2]);
        fmu->model_identifier = copy(t[3]);
        fmu->guid = copy(t[4]);
        fmu->line = error_line;
    } else if (strcmp(t[0], "param") == 0) {
        expect_fields(t, n, 5, "param <fmu-name> real|integer|boolean <valueReference> <value>");
        Param param = {.line = error_line, .ref = parse_reference(t[3])};
        if (same_ignoring_case(t[2], "real")) {
            param.type = PARAM_REAL;
            param.real = parse_real(t[4], "real");
        } else if (same_ignoring_case(t[2], "integer")) {
            param.type = PARAM_INTEGER;
            param.integer = parse_integer(t[4]);
        } else if (same_ignoring_case(t[2], "boolean")) {
            param.type = PARAM_BOOLEAN;
            param.boolean = parse_boolean(t[4]);
        } else {
            plan_error("unknown parameter type '%s' (expected real, integer or boolean)", t[2]);
        }
        param.fmu_name = copy(t[1]);
        GROW(plan->params, plan->n_params, plan->params_capacity);
        plan->params[plan->n_params++] = param;
    } else if (strcmp(t[0], "output") == 0) {
        expect_fields(t, n, 3, "output <fmu-name> <valueReference>");
        Output output = {.line = error_line, .ref = parse_reference(t[2])};
        output.fmu_name = copy(t[1]);
        GROW(plan->outputs, plan->n_outputs, plan->outputs_capacity);
        plan->outputs[plan->n_outputs++] = output;
    } else if (strcmp(t[0], "connect") == 0) {
        expect_fields(t, n, 5, "connect <from-fmu> <from-vr> <to-fmu> <to-vr>");
        Connection connection = {.line = error_line, .from_ref = parse_reference(t[2]),
                                 .to_ref = parse_reference(t[4])};
        connection.from_name = copy(t[1]);
        connection.from_token = copy(t[2]);
        connection.to_name = copy(t[3]);
        GROW(plan->connections, plan->n_connections, plan->connections_capacity);
        plan->connections[plan->n_connections++] = connection;
    } else if (strcmp(t[0], "run") == 0) {
        expect_fields(t, n, 5, "run <start_time> <step_size> <number_of_steps> <repeats>");
        if (plan->have_run)
            plan_error("second '%s' line", t[0]);
        plan->start_time = parse_finite(t[1], "start time");
        plan->step_size = parse_finite(t[2], "step size");
        if (!(plan->step_size > 0.0))
            plan_error("bad step size '%s' (must be > 0)", t[2]);
        /* up to 2^53 steps, so that every step index is exact as a double */
        plan->steps = parse_count(t[3], "number of steps", 1ULL << 53);
        plan->repeats = parse_count(t[4], "number of repeats", ULLONG_MAX);
        if (plan->repeats == 0)
            plan_error("bad number of repeats '%s' (must be >= 1)", t[4]);
        plan->have_run = 1;
    } else {
        plan_error("unknown keyword '%s'", t[0]);
    }
}

/* Split a line in place into its fields, up to a field starting with '#'. */
static size_t split(char *line, char ***tokens, size_t *capacity)
{
    size_t count = 0;
    char *s = line;
    for (;;) {
        while (*s == ' ' || *s == '\t' || *s == '\r' || *s == '\n' || *s == '\v' || *s == '\f')
            s++;
        if (*s == '\0' || *s == '#')
            return count;
        GROW(*tokens, count, *capacity);
        (*tokens)[count++] = s;
        while (*s != '\0' && *s != ' ' && *s != '\t' && *s != '\r' && *s != '\n' && *s != '\v' && *s != '\f')
            s++;
        if (*s != '\0')
            *s++ = '\0';
    }
}

/* Per FMU: its recorded outputs (references and CSV columns) and the routes to its targets. */
static void link_plan(Plan *plan)
{
    for (size_t i = 0; i < plan->n_params; i++)
        plan->params[i].fmu = resolve_fmu(plan, plan->params[i].fmu_name, plan->params[i].line);
    for (size_t column = 0; column < plan->n_outputs; column++) {
        Output *output = &plan->outputs[column];
        output->fmu = resolve_fmu(plan, output->fmu_name, output->line);
        Fmu *fmu = &plan->fmus[output->fmu];
        for (size_t k = 0; k < fmu->n_outputs; k++) {
            if (fmu->output_refs[k] == output->ref) {
                error_line = output->line;
                plan_error("duplicate output '%lu' of fmu '%s'", (unsigned long)output->ref, fmu->name);
            }
        }
        GROW(fmu->output_refs, fmu->n_outputs, fmu->refs_capacity);
        GROW(fmu->output_columns, fmu->n_outputs, fmu->columns_capacity);
        fmu->output_refs[fmu->n_outputs] = output->ref;
        fmu->output_columns[fmu->n_outputs] = column;
        fmu->n_outputs++;
    }
    for (size_t i = 0; i < plan->n_connections; i++) {
        Connection *connection = &plan->connections[i];
        connection->from = resolve_fmu(plan, connection->from_name, connection->line);
        connection->to = resolve_fmu(plan, connection->to_name, connection->line);
        Fmu *source = &plan->fmus[connection->from];
        size_t position = 0;
        while (position < source->n_outputs && source->output_refs[position] != connection->from_ref)
            position++;
        if (position == source->n_outputs) {
            error_line = connection->line;
            plan_error("connected output '%s' of fmu '%s' is not listed in an 'output' line",
                       connection->from_token, source->name);
        }
        size_t r = 0;
        while (r < source->n_routes && source->routes[r].target != connection->to)
            r++;
        if (r == source->n_routes) {
            GROW(source->routes, source->n_routes, source->routes_capacity);
            memset(&source->routes[r], 0, sizeof source->routes[r]);
            source->routes[r].target = connection->to;
            source->n_routes++;
        }
        Route *route = &source->routes[r];
        GROW(route->inputs, route->count, route->inputs_capacity);
        GROW(route->positions, route->count, route->positions_capacity);
        route->inputs[route->count] = connection->to_ref;
        route->positions[route->count] = position;
        route->count++;
    }
    for (size_t i = 0; i < plan->n_fmus; i++) {
        Fmu *fmu = &plan->fmus[i];
        fmu->output_values = allocate(fmu->n_outputs, sizeof *fmu->output_values);
        for (size_t r = 0; r < fmu->n_routes; r++)
            fmu->routes[r].values = allocate(fmu->routes[r].count, sizeof *fmu->routes[r].values);
    }
}

static void read_plan(Plan *plan, const char *path)
{
    memset(plan, 0, sizeof *plan);
    plan->path = path;
    error_plan = plan;
    FILE *file = fopen(path, "r");
    if (file == NULL) {
        fprintf(stderr, "fmi_host: cannot open plan '%s': %s\n", path, strerror(errno));
        exit(EXIT_PLAN);
    }
    char *line = NULL, **tokens = NULL;
    size_t line_capacity = 0, tokens_capacity = 0;
    error_line = 0;
    for (;;) {
        errno = 0;
        if (getline(&line, &line_capacity, file) < 0)
            break;
        error_line++;
        size_t count = split(line, &tokens, &tokens_capacity);
        if (count > 0)
            parse_statement(plan, tokens, count);
    }
    if (ferror(file) || !feof(file)) {
        if (errno == ENOMEM)
            out_of_memory();
        fprintf(stderr, "fmi_host: cannot read plan '%s': %s\n", path, strerror(errno));
        exit(EXIT_PLAN);
    }
    fclose(file);
    free(line);
    free(tokens);
    if (!plan->have_run)
        plan_error("missing 'run' line at the end of the plan");
    if (plan->n_fmus == 0)
        plan_error("no 'fmu' line in the plan");
    link_plan(plan);
}

static void free_plan(Plan *plan)
{
    for (size_t i = 0; i < plan->n_fmus; i++) {
        Fmu *fmu = &plan->fmus[i];
        free(fmu->name);
        free(fmu->unzipdir);
        free(fmu->model_identifier);
        free(fmu->guid);
        free(fmu->resource_uri);
        free(fmu->output_refs);
        free(fmu->output_columns);
        free(fmu->output_values);
        for (size_t r = 0; r < fmu->n_routes; r++) {
            free(fmu->routes[r].inputs);
            free(fmu->routes[r].positions);
            free(fmu->routes[r].values);
        }
        free(fmu->routes);
    }
    for (size_t i = 0; i < plan->n_params; i++)
        free(plan->params[i].fmu_name);
    for (size_t i = 0; i < plan->n_outputs; i++)
        free(plan->outputs[i].fmu_name);
    for (size_t i = 0; i < plan->n_connections; i++) {
        free(plan->connections[i].from_name);
        free(plan->connections[i].to_name);
        free(plan->connections[i].from_token);
    }
    free(plan->fmus);
    free(plan->params);
    free(plan->outputs);
    free(plan->connections);
}

/* ---- loading ------------------------------------------------------------------------- */

static char *current_directory(void)
{
    for (size_t size = 256;; size *= 2) {
        char *buffer = allocate(size, 1);
        if (getcwd(buffer, size) != NULL)
            return buffer;
        free(buffer);
        if (errno != ERANGE || size > SIZE_MAX / 2) {
            fprintf(stderr, "fmi_host: cannot get the current directory: %s\n", strerror(errno));
            die(EXIT_SYSTEM);
        }
    }
}

/* file:// URI of <unzipdir>/resources, percent-encoded as fmpy's Path.as_uri() does. */
static char *resource_uri(const char *unzipdir)
{
    char *directory = NULL;
    if (unzipdir[0] != '/') {
        char *cwd = current_directory();
        directory = format("%s/%s", cwd, unzipdir);
        free(cwd);
    } else {
        directory = copy(unzipdir);
    }
    size_t length = strlen(directory);
    while (length > 1 && directory[length - 1] == '/')
        directory[--length] = '\0';
    char *path = format("%s/resources", directory);
    free(directory);
    length = strlen(path);
    if (length > (SIZE_MAX - 8) / 3)
        out_of_memory();
    char *uri = allocate(3 * length + 8, 1);
    char *out = uri + sprintf(uri, "file://");
    for (const unsigned char *c = (const unsigned char *)path; *c != '\0'; c++) {
        if ((*c >= 'A' && *c <= 'Z') || (*c >= 'a' && *c <= 'z') || (*c >= '0' && *c <= '9') ||
            strchr("/_.-~", *c) != NULL)
            *out++ = (char)*c;
        else
            out += sprintf(out, "%%%02X", (unsigned)*c);
    }
    *out = '\0';
    free(path);
    return uri;
}

static void resolve(Fmu *fmu, const char *library_path, const char *name, void *function, size_t size)
{
    dlerror();
    void *symbol = dlsym(fmu->library, name);
    const char *error = dlerror();
    if (symbol == NULL || error != NULL) {
        fprintf(stderr, "fmi_host: fmu '%s': %s has no function %s: %s\n", fmu->name, library_path, name,
                error != NULL ? error : "NULL symbol");
        die(EXIT_LOAD);
    }
    /* POSIX guarantees a dlsym result converts to a function pointer; memcpy keeps ISO C quiet */
    memcpy(function, &symbol, size);
}

#define RESOLVE(fmu, path, field, name) resolve((fmu), (path), (name), &(fmu)->api.field, sizeof (fmu)->api.field)

/* Libraries are never dlclose()d: native tools differ there, and an FMU (pythonfmu's) may
 * leave code running that outlives its instances. */
static void load(Fmu *fmu)
{
    char *path = format("%s/binaries/linux64/%s.so", fmu->unzipdir, fmu->model_identifier);
    fmu->library = dlopen(path, RTLD_NOW | RTLD_LOCAL);
    if (fmu->library == NULL) {
        const char *error = dlerror();
        fprintf(stderr, "fmi_host: fmu '%s': cannot load %s: %s\n", fmu->name, path,
                error != NULL ? error : "unknown error");
        die(EXIT_LOAD);
    }
    RESOLVE(fmu, path, instantiate, "fmi2Instantiate");
    RESOLVE(fmu, path, free_instance, "fmi2FreeInstance");
    RESOLVE(fmu, path, setup_experiment, "fmi2SetupExperiment");
    RESOLVE(fmu, path, enter_initialization_mode, "fmi2EnterInitializationMode");
    RESOLVE(fmu, path, exit_initialization_mode, "fmi2ExitInitializationMode");
    RESOLVE(fmu, path, terminate, "fmi2Terminate");
    RESOLVE(fmu, path, get_real, "fmi2GetReal");
    RESOLVE(fmu, path, set_real, "fmi2SetReal");
    RESOLVE(fmu, path, set_integer, "fmi2SetInteger");
    RESOLVE(fmu, path, set_boolean, "fmi2SetBoolean");
    RESOLVE(fmu, path, do_step, "fmi2DoStep");
    free(path);
    fmu->resource_uri = resource_uri(fmu->unzipdir);
}

/* ---- running ------------------------------------------------------------------------- */

static void check(Fmu *fmu, const char *call, double time, fmi2Status status)
{
    if (status <= fmi2Warning)
        return;
    if (status == fmi2Fatal)
        fmu->fatal = 1;
    fprintf(stderr, "fmi_host: %s failed: fmu '%s', t = %.17g, status %s (%d)\n", call, fmu->name, time,
            status_name(status), (int)status);
    die(EXIT_FMI);
}

/* start + k * step rounded as Python's start_time + n * step; volatile keeps the product
 * its own rounding (no fused multiply-add under any contraction setting) */
static double grid_time(double start, double step, unsigned long long k)
{
    volatile double offset = (double)k * step;
    return start + offset;
}

static void propagate(Plan *plan, Fmu *fmu, double time)
{
    check(fmu, "fmi2GetReal", time,
          fmu->api.get_real(fmu->component, fmu->output_refs, fmu->n_outputs, fmu->output_values));
    for (size_t r = 0; r < fmu->n_routes; r++) {
        Route *route = &fmu->routes[r];
        Fmu *target = &plan->fmus[route->target];
        for (size_t k = 0; k < route->count; k++)
            route->values[k] = fmu->output_values[route->positions[k]];
        check(target, "fmi2SetReal", time,
              target->api.set_real(target->component, route->inputs, route->count, route->values));
    }
}

static void propagate_all(Plan *plan, double time)
{
    for (size_t i = 0; i < plan->n_fmus; i++)
        propagate(plan, &plan->fmus[i], time);
}

static void write_failed(const char *path)
{
    fprintf(stderr, "fmi_host: cannot write %s: %s\n", path, strerror(errno));
    die(EXIT_SYSTEM);
}

static void write_row(const Plan *plan, FILE *csv, const char *path, double time, double *row)
{
    for (size_t i = 0; i < plan->n_fmus; i++) {
        const Fmu *fmu = &plan->fmus[i];
        for (size_t k = 0; k < fmu->n_outputs; k++)
            row[fmu->output_columns[k]] = fmu->output_values[k];
    }
    if (fprintf(csv, "%.17g", time) < 0)
        write_failed(path);
    for (size_t column = 0; column < plan->n_outputs; column++)
        if (fprintf(csv, ",%.17g", row[column]) < 0)
            write_failed(path);
    if (fputc('\n', csv) == EOF)
        write_failed(path);
}

static void run_once(Plan *plan, const char *out_prefix, unsigned long long repeat, double *row)
{
    const double start = plan->start_time, step = plan->step_size;
    char *path = format("%s.%llu.csv", out_prefix, repeat);
    FILE *csv = fopen(path, "w");
    if (csv == NULL)
        write_failed(path);
    live_csv = csv;
    if (fputs("time", csv) == EOF)
        write_failed(path);
    for (size_t column = 0; column < plan->n_outputs; column++) {
        const Output *output = &plan->outputs[column];
        if (fprintf(csv, ",%s.%lu", plan->fmus[output->fmu].name, (unsigned long)output->ref) < 0)
            write_failed(path);
    }
    if (fputc('\n', csv) == EOF)
        write_failed(path);

    for (size_t i = 0; i < plan->n_fmus; i++) {
        Fmu *fmu = &plan->fmus[i];
        fmu->fatal = 0;
        fmu->component = fmu->api.instantiate(fmu->name, fmi2CoSimulation, fmu->guid, fmu->resource_uri,
                                              &callbacks, fmi2False, fmi2False);
        if (fmu->component == NULL) {
            fprintf(stderr, "fmi_host: fmi2Instantiate failed: fmu '%s', t = %.17g, returned NULL\n",
                    fmu->name, start);
            die(EXIT_FMI);
        }
    }
    for (size_t i = 0; i < plan->n_fmus; i++) {
        Fmu *fmu = &plan->fmus[i];
        check(fmu, "fmi2SetupExperiment", start,
              fmu->api.setup_experiment(fmu->component, fmi2False, 0.0, start, fmi2False, 0.0));
    }
    for (size_t i = 0; i < plan->n_params; i++) {
        const Param *param = &plan->params[i];
        Fmu *fmu = &plan->fmus[param->fmu];
        switch (param->type) {
        case PARAM_REAL:
            check(fmu, "fmi2SetReal", start, fmu->api.set_real(fmu->component, &param->ref, 1, &param->real));
            break;
        case PARAM_INTEGER:
            check(fmu, "fmi2SetInteger", start,
                  fmu->api.set_integer(fmu->component, &param->ref, 1, &param->integer));
            break;
        case PARAM_BOOLEAN:
            check(fmu, "fmi2SetBoolean", start,
                  fmu->api.set_boolean(fmu->component, &param->ref, 1, &param->boolean));
            break;
        }
    }
    for (size_t i = 0; i < plan->n_fmus; i++)
        check(&plan->fmus[i], "fmi2EnterInitializationMode", start,
              plan->fmus[i].api.enter_initialization_mode(plan->fmus[i].component));
    propagate_all(plan, start);
    for (size_t i = 0; i < plan->n_fmus; i++)
        check(&plan->fmus[i], "fmi2ExitInitializationMode", start,
              plan->fmus[i].api.exit_initialization_mode(plan->fmus[i].component));
    propagate_all(plan, start);
    write_row(plan, csv, path, start, row);

    for (unsigned long long n = 0; n < plan->steps; n++) {
        const double t = grid_time(start, step, n), next = grid_time(start, step, n + 1);
        for (size_t i = 0; i < plan->n_fmus; i++)
            check(&plan->fmus[i], "fmi2DoStep", t,
                  plan->fmus[i].api.do_step(plan->fmus[i].component, t, step, fmi2True));
        propagate_all(plan, next);
        write_row(plan, csv, path, next, row);
    }

    const double end = grid_time(start, step, plan->steps);
    for (size_t i = 0; i < plan->n_fmus; i++) {
        Fmu *fmu = &plan->fmus[i];
        check(fmu, "fmi2Terminate", end, fmu->api.terminate(fmu->component));
        fmu->api.free_instance(fmu->component);
        fmu->component = NULL;
    }
    live_csv = NULL;
    if (fclose(csv) != 0)
        write_failed(path);
    printf("repeat %llu: %llu rows written to %s\n", repeat, plan->steps + 1, path);
    free(path);
}

int main(int argc, char **argv)
{
    if (argc != 3) {
        fprintf(stderr, "usage: %s PLAN OUT_PREFIX\n", argc > 0 ? argv[0] : "fmi_host");
        return EXIT_PLAN;
    }
    Plan plan;
    read_plan(&plan, argv[1]);
    live_plan = &plan;
    for (size_t i = 0; i < plan.n_fmus; i++)
        load(&plan.fmus[i]);
    double *row = allocate(plan.n_outputs, sizeof *row);
    for (unsigned long long repeat = 0; repeat < plan.repeats; repeat++)
        run_once(&plan, argv[2], repeat, row);
    free(row);
    live_plan = NULL;
    free_plan(&plan);
    if (fflush(stdout) != 0) {
        fprintf(stderr, "fmi_host: cannot write the summary: %s\n", strerror(errno));
        return EXIT_SYSTEM;
    }
    return EXIT_SUCCESS;
}
