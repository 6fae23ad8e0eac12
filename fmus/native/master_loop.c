/* The co-simulation master's communication steps in C (fmus/master.py, CoSimulation.advance):
   per step, in the master's order, fmi2DoStep of each FMU, one fmi2GetReal of its recorded
   outputs into the row of values, one fmi2SetReal per route to a connected FMU, then the row
   copied into the result table. The same calls, on the same arrays, in the same order as the
   master's Python loop, without the interpreter between them. Any FMU's functions (they are
   called through the pointers its library exports, under whatever lock the FMU takes). */

#include <stddef.h>
#include <string.h>

#include "fmi2FunctionTypes.h"

typedef struct {
    void *instance;                        /* fmi2Component */
    fmi2DoStepTYPE *do_step;
    fmi2GetRealTYPE *get_real;
    fmi2SetRealTYPE *set_real;
    const fmi2ValueReference *outputs;     /* the recorded outputs, read into values + offset */
    size_t output_count;
    size_t offset;
    size_t first_route, route_count;       /* this component's routes in the route array */
} MasterComponent;

typedef struct {
    size_t target;                         /* the component the route feeds */
    const fmi2ValueReference *refs;
    size_t count;
    const ptrdiff_t *positions;            /* the sources' places in values; gathered into buffer */
    double *buffer;                        /* NULL: the values are consecutive in the row */
    size_t first;                          /* ...from this place */
} MasterRoute;

/* The call that failed: its component, which call (0 fmi2DoStep, 1 fmi2GetReal, 2 fmi2SetReal
   of the route's target), its status. */
typedef struct {
    size_t component;
    int call;
    int status;
} MasterFailure;

static int propagate(const MasterComponent *c, const MasterComponent *components, const MasterRoute *routes,
                     double *values, MasterFailure *failure, size_t index)
{
    fmi2Status status = c->get_real(c->instance, c->outputs, c->output_count, values + c->offset);
    if (status > fmi2Warning) {
        failure->component = index;
        failure->call = 1;
        failure->status = (int)status;
        return 0;
    }
    for (size_t r = c->first_route; r < c->first_route + c->route_count; r++) {
        const MasterRoute *route = &routes[r];
        const double *source = values + route->first;
        if (route->buffer != NULL) {
            for (size_t k = 0; k < route->count; k++) route->buffer[k] = values[route->positions[k]];
            source = route->buffer;
        }
        const MasterComponent *target = &components[route->target];
        status = target->set_real(target->instance, route->refs, route->count, source);
        if (status > fmi2Warning) {
            failure->component = route->target;
            failure->call = 2;
            failure->status = (int)status;
            return 0;
        }
    }
    return 1;
}

/* `steps` communication steps from step number `n0` (t = start + n step, never a running sum);
   row k of them goes to table[row0 + k] (width values each). Returns the steps completed; where
   fewer than `steps`, `failure` names the call that failed in the next one. */
__attribute__((visibility("default")))
long coflex_master_advance(long steps, long n0, double start, double step, int jacobi, int no_set_prior,
                           size_t count, const MasterComponent *components, const MasterRoute *routes,
                           double *values, size_t width, double *table, long row0, MasterFailure *failure)
{
    for (long k = 0; k < steps; k++) {
        double t = start + (double)(n0 + k) * step;
        for (size_t i = 0; i < count; i++) {
            const MasterComponent *c = &components[i];
            fmi2Status status = c->do_step(c->instance, t, step, no_set_prior ? fmi2True : fmi2False);
            if (status > fmi2Warning) {
                failure->component = i;
                failure->call = 0;
                failure->status = (int)status;
                return k;
            }
            if (!jacobi && !propagate(c, components, routes, values, failure, i)) return k;
        }
        if (jacobi) {
            for (size_t i = 0; i < count; i++) {
                if (!propagate(&components[i], components, routes, values, failure, i)) return k;
            }
        }
        values[0] = start + (double)(n0 + k + 1) * step;
        memcpy(table + (size_t)(row0 + k) * width, values, width * sizeof *values);
    }
    return steps;
}
