/*
 * softpcc FMI layer -- instance management, logging, variable access and
 * the event/state machinery shared by FMI 2.0 and FMI 3.0 (see model.h).
 */
#include <ctype.h>
#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "model.h"

/* the layer's functions name themselves generically ("setFloat64: ..."); the
 * importer reads the name of the FMI function it called, in its FMI version */
static const char *const API_NAMES[][3] = {
    {"setFloat64", "fmi2SetReal", "fmi3SetFloat64"},
    {"getFloat64", "fmi2GetReal", "fmi3GetFloat64"},
    {"getContinuousStates", "fmi2GetContinuousStates", "fmi3GetContinuousStates"},
    {"setContinuousStates", "fmi2SetContinuousStates", "fmi3SetContinuousStates"},
    {"getDerivatives", "fmi2GetDerivatives", "fmi3GetContinuousStateDerivatives"},
    {"setTime", "fmi2SetTime", "fmi3SetTime"},
    {"enterInitializationMode", "fmi2EnterInitializationMode", "fmi3EnterInitializationMode"},
    {"doStep", "fmi2DoStep", "fmi3DoStep"},
    {"instantiate", "fmi2Instantiate", "fmi3Instantiate"},
    {"getFMUState", "fmi2GetFMUstate", "fmi3GetFMUState"},
    {"setFMUState", "fmi2SetFMUstate", "fmi3SetFMUState"},
    {"freeFMUState", "fmi2FreeFMUstate", "fmi3FreeFMUState"},
    {"serializedFMUStateSize", "fmi2SerializedFMUstateSize", "fmi3SerializedFMUStateSize"},
    {"serializeFMUState", "fmi2SerializeFMUstate", "fmi3SerializeFMUState"},
    {"deserializeFMUState", "fmi2DeSerializeFMUstate", "fmi3DeserializeFMUState"},
};

static void apiName(ModelInstance *comp, char *buf, size_t n) {
    const int col = comp->fmiVersion == 2 ? 1 : 2;
    for (size_t i = 0; i < sizeof(API_NAMES) / sizeof(API_NAMES[0]); i++) {
        const size_t len = strlen(API_NAMES[i][0]);
        if (strncmp(buf, API_NAMES[i][0], len) == 0 && buf[len] == ':') {
            char rest[1024];
            snprintf(rest, sizeof(rest), "%s", buf + len);
            snprintf(buf, n, "%s%s", API_NAMES[i][col], rest);
            return;
        }
    }
}

/* the instance's state by the standard's name (FMI 2.0 and 3.0 name Step Mode differently) */
const char *stateName(ModelInstance *comp) {
    switch (comp->state) {
    case ST_INSTANTIATED: return "Instantiated";
    case ST_INIT: return "Initialization Mode";
    case ST_EVENT: return "Event Mode";
    case ST_CONTINUOUS: return "Continuous-Time Mode";
    case ST_STEP: return comp->fmiVersion == 2 ? "Step Complete" : "Step Mode";
    case ST_STEP_FAILED: return "Step Failed";
    case ST_TERMINATED: return "Terminated";
    case ST_ERROR: return "Error";
    default: return "an unknown state";
    }
}

static void logMessage(ModelInstance *comp, int status, const char *category,
                       const char *fmt, va_list args) {
    char buf[1024];
    vsnprintf(buf, sizeof(buf), fmt, args);
    apiName(comp, buf, sizeof(buf));
    /* the message is passed pre-formatted: never let '%' reach a printf-style logger */
    for (char *c = buf; *c; c++) if (*c == '%') *c = ' ';
    if (comp->fmiVersion == 2 && comp->logger2) {
        comp->logger2(comp->env, comp->instanceName, status, category, buf);
    } else if (comp->fmiVersion == 3 && comp->logger3) {
        comp->logger3(comp->env, status, category, buf);
    }
}

void logError(ModelInstance *comp, const char *fmt, ...) {
    va_list args;
    va_start(args, fmt);
    logMessage(comp, ST_ERR, "logStatusError", fmt, args);
    va_end(args);
}

void logEvent(ModelInstance *comp, const char *fmt, ...) {
    if (!comp->loggingOn) return;
    va_list args;
    va_start(args, fmt);
    logMessage(comp, ST_OK, "logEvents", fmt, args);
    va_end(args);
}

/* one line per evaluation (category logEvaluations), only with logging on: lets
 * an importer count the model's evaluations (softpcc bench ocp) */
void logEvaluation(ModelInstance *comp, const char *what) {
    if (!comp->loggingOn) return;
    if (comp->fmiVersion == 2 && comp->logger2) {
        comp->logger2(comp->env, comp->instanceName, ST_OK, "logEvaluations", what);
    } else if (comp->fmiVersion == 3 && comp->logger3) {
        comp->logger3(comp->env, ST_OK, "logEvaluations", what);
    }
}

bool invalidState(ModelInstance *comp, const char *f, int allowed) {
    if (!comp) return true;
    if (!(comp->state & allowed)) {
        logError(comp, "%s: not allowed in %s.", f, stateName(comp));
        return true;
    }
    return false;
}

void setStartValues(ModelInstance *comp) {
    for (size_t i = 0; i < N_VARS; i++) comp->v[i] = VARS[i].start;
    comp->isDirty = true;
}

ModelInstance *createInstance(int fmiVersion, InterfaceType type, const char *instanceName,
                              const char *token, Logger2 l2, Logger3 l3, void *env,
                              bool loggingOn) {
    ModelInstance *comp = (ModelInstance *)calloc(1, sizeof(ModelInstance));
    if (!comp) return NULL;
    comp->fmiVersion = fmiVersion;
    comp->type = type;
    comp->logger2 = l2;
    comp->logger3 = l3;
    comp->env = env;
    comp->loggingOn = loggingOn;
    const char *name = instanceName ? instanceName : "";
    comp->instanceName = (char *)malloc(strlen(name) + 1);
    if (!comp->instanceName) { free(comp); return NULL; }
    strcpy(comp->instanceName, name);
    /* FMI 2.0 2.1.5 / FMI 3.0 2.3.1: instanceName is a non-empty string
     * identifying the instance (in log messages): whitespace alone is as
     * useless as "" */
    bool blank = true;
    for (const char *ch = name; *ch; ch++)
        if (!isspace((unsigned char)*ch)) { blank = false; break; }
    if (blank) {
        logError(comp, "instantiate: instanceName must not be NULL, empty or blank.");
        freeInstance(comp);
        return NULL;
    }
    /* the GUID / instantiation token is how the FMU checks that the importer
     * read this FMU's modelDescription.xml: a missing one cannot be checked */
    if (!token) {
        logError(comp, "instantiate: the GUID/instantiation token is NULL (expected '%s').",
                 INSTANTIATION_TOKEN);
        freeInstance(comp);
        return NULL;
    }
    if (strcmp(token, INSTANTIATION_TOKEN) != 0) {
        logError(comp, "instantiate: wrong GUID/instantiation token '%s' (expected '%s').",
                 token, INSTANTIATION_TOKEN);
        freeInstance(comp);
        return NULL;
    }
    setStartValues(comp);
    if (model_instantiate(comp) != ST_OK) {
        freeInstance(comp);
        return NULL;
    }
    comp->state = ST_INSTANTIATED;
    return comp;
}

void freeInstance(ModelInstance *comp) {
    if (!comp) return;
    model_free(comp);
    free(comp->instanceName);
    free(comp);
}

Status resetInstance(ModelInstance *comp) {
    model_free(comp);
    setStartValues(comp);
    comp->startTime = 0;
    comp->stopTimeDefined = false;
    comp->nextEventTimeDefined = false;
    comp->terminateSimulation = false;
    comp->nSteps = 0;
    if (model_instantiate(comp) != ST_OK) { comp->state = ST_ERROR; return ST_ERR; }
    comp->state = ST_INSTANTIATED;
    return ST_OK;
}

static bool isContinuousState(unsigned vr) {
#if N_STATES > 0
    for (size_t i = 0; i < N_STATES; i++) if (STATE_VRS[i] == vr) return true;
#else
    (void)vr;
#endif
    return false;
}

static bool mayBeSet(ModelInstance *comp, unsigned vr, const VarInfo *vi) {
    int before = ST_INSTANTIATED | ST_INIT;
    switch (vi->causality) {
    case CAUS_INDEPENDENT:
    case CAUS_CALCULATED_PARAMETER:
        return false;
    case CAUS_INPUT:
        return comp->state & (before | ST_EVENT | ST_CONTINUOUS | ST_STEP);
    case CAUS_PARAMETER:
        if (vi->variability == VARI_CONSTANT) return false;
        if (vi->variability == VARI_TUNABLE) {
#ifdef TUNABLE_IN_CONTINUOUS_TIME
            /* a model without discrete states or events (the plant): a tunable
             * parameter changed in Continuous-Time Mode acts as at an event with
             * nothing to update; CasADi's FMU import sets parameters there */
            if (comp->type == IF_MODEL_EXCHANGE && (comp->state & ST_CONTINUOUS)) return true;
#endif
            return comp->state & (before | ST_EVENT | ST_STEP);
        }
        return comp->state & before;
    default:
        /* outputs and locals: only start values (initial="exact") before init;
         * the continuous states of model exchange also in Event and
         * Continuous-Time Mode, as fmi*SetContinuousStates does (FMI 3.0.2,
         * fmi-standard#1952: fmi3Set{VariableType} may set continuous states;
         * the FMI 2 layer accepts the same, as CasADi's FMU import expects) */
        if (comp->type == IF_MODEL_EXCHANGE && (comp->state & (ST_EVENT | ST_CONTINUOUS)) &&
            isContinuousState(vr))
            return true;
        return vi->settable && vi->variability != VARI_CONSTANT && (comp->state & before);
    }
}

static const char *const CAUSALITY_NAMES[] = {"independent", "parameter",
                                              "calculatedParameter", "input", "output",
                                              "local"};
static const char *const VARIABILITY_NAMES[] = {"constant", "fixed", "tunable", "discrete",
                                                "continuous"};

static const char *const TYPE_NAMES[] = {"Float64", "Int32", "Boolean", "Enumeration"};

/* the FMI 2 names of the types (Real, Integer; an enumeration is set as an Integer) */
static const char *typeName(ModelInstance *comp, VarType t) {
    if (comp->fmiVersion == 2) return t == T_FLOAT64 ? "Real" : t == T_BOOLEAN ? "Boolean"
                                                                               : "Integer";
    return TYPE_NAMES[t];
}

static bool checkType(ModelInstance *comp, const char *f, VarType type, unsigned vr) {
    if (VARS[vr].type == type) return true;
    /* FMI 2 sets and gets an enumeration with fmi2SetInteger / fmi2GetInteger */
    if (comp->fmiVersion == 2 && type == T_INT32 && VARS[vr].type == T_ENUMERATION) return true;
    logError(comp, "%s: variable %s (value reference %u) is of type %s, not %s.", f,
             VARS[vr].name, vr, typeName(comp, VARS[vr].type), typeName(comp, type));
    return false;
}

Status setFloat64(ModelInstance *comp, const unsigned vr[], size_t nvr, const double value[]) {
    return setValues(comp, "setFloat64", T_FLOAT64, vr, nvr, value);
}

Status setValues(ModelInstance *comp, const char *f, VarType type, const unsigned vr[],
                 size_t nvr, const double value[]) {
    if (nvr > 0 && (!vr || !value)) { logError(comp, "%s: NULL argument.", f); return ST_ERR; }
    for (size_t i = 0; i < nvr; i++) {
        if (vr[i] >= N_VARS) {
            logError(comp, "%s: unknown value reference %u.", f, vr[i]);
            return ST_ERR;
        }
        if (!checkType(comp, f, type, vr[i])) return ST_ERR;
        const VarInfo *vi = &VARS[vr[i]];
        if (!mayBeSet(comp, vr[i], vi)) {
            logError(comp, "%s: variable %s (value reference %u, causality %s, "
                     "variability %s) cannot be set in %s.", f, vi->name, vr[i],
                     CAUSALITY_NAMES[vi->causality], VARIABILITY_NAMES[vi->variability],
                     stateName(comp));
            return ST_ERR;
        }
        if (!isfinite(value[i])) {
            logError(comp, "%s: value of %s (value reference %u) is not finite.", f,
                     vi->name, vr[i]);
            return ST_ERR;
        }
        if (vi->causality == CAUS_PARAMETER && (value[i] < vi->min || value[i] > vi->max)) {
            logError(comp, "%s: value %.17g of parameter %s is outside [%.17g, %.17g].", f,
                     value[i], vi->name, vi->min, vi->max);
            return ST_ERR;
        }
    }
    for (size_t i = 0; i < nvr; i++) comp->v[vr[i]] = value[i];
    if (nvr > 0) comp->isDirty = true;
    return ST_OK;
}

Status updateIfDirty(ModelInstance *comp) {
    if (!comp->isDirty) return ST_OK;
    Status s;
    if (comp->state & (ST_INSTANTIATED | ST_INIT)) {
        s = model_initialize(comp);   /* preview of the initial values */
    } else {
        s = model_calculateValues(comp);
    }
    if (s == ST_OK) comp->isDirty = false;
    return s;
}

Status getFloat64(ModelInstance *comp, const unsigned vr[], size_t nvr, double value[]) {
    return getValues(comp, "getFloat64", T_FLOAT64, vr, nvr, value);
}

Status getValues(ModelInstance *comp, const char *f, VarType type, const unsigned vr[],
                 size_t nvr, double value[]) {
    if (nvr > 0 && (!vr || !value)) { logError(comp, "%s: NULL argument.", f); return ST_ERR; }
    for (size_t i = 0; i < nvr; i++) {
        if (vr[i] >= N_VARS) {
            logError(comp, "%s: unknown value reference %u.", f, vr[i]);
            return ST_ERR;
        }
        if (!checkType(comp, f, type, vr[i])) return ST_ERR;
    }
    if (!(comp->state & (ST_ERROR | ST_STEP_FAILED | ST_TERMINATED))) {
        Status s = updateIfDirty(comp);
        if (s != ST_OK) return s;
        if ((s = model_prepareGet(comp, vr, nvr)) != ST_OK) return s;
    }
    for (size_t i = 0; i < nvr; i++) value[i] = comp->v[vr[i]];
    return ST_OK;
}

Status enterInitialization(ModelInstance *comp, double startTime, bool stopTimeDefined,
                           double stopTime) {
    if (!isfinite(startTime) || (stopTimeDefined && !(stopTime >= startTime))) {
        logError(comp, "enterInitializationMode: invalid start/stop time %g/%g.", startTime,
                 stopTime);
        return ST_ERR;
    }
    comp->startTime = startTime;
    comp->stopTimeDefined = stopTimeDefined;
    comp->stopTime = stopTime;
    TIME = startTime;
    comp->state = ST_INIT;
    comp->isDirty = true;
    return ST_OK;
}

Status exitInitialization(ModelInstance *comp) {
    comp->nextEventTimeDefined = false;
    Status s = model_initialize(comp);
    if (s != ST_OK) { comp->state = ST_ERROR; return s; }
    comp->isDirty = true;
    s = model_calculateValues(comp);
    if (s != ST_OK) { comp->state = ST_ERROR; return s; }
    comp->isDirty = false;
    comp->state = comp->type == IF_CO_SIMULATION ? ST_STEP : ST_EVENT;
    return ST_OK;
}

Status eventUpdate(ModelInstance *comp) {
    comp->valuesOfContinuousStatesChanged = false;
    if (comp->nextEventTimeDefined && TIME >= comp->nextEventTime - EVENT_EPS) {
        Status s = model_eventUpdate(comp);
        if (s != ST_OK) return s;
        comp->isDirty = true;
    }
    return updateIfDirty(comp);
}

Status getContinuousStates(ModelInstance *comp, double x[], size_t nx) {
    if (nx != N_STATES) {
        logError(comp, "getContinuousStates: nx = %zu, expected %d.", nx, (int)N_STATES);
        return ST_ERR;
    }
    if (nx > 0 && !x) { logError(comp, "getContinuousStates: x is NULL."); return ST_ERR; }
    for (size_t i = 0; i < nx; i++) x[i] = comp->v[STATE_VRS[i]];
    return ST_OK;
}

Status setContinuousStates(ModelInstance *comp, const double x[], size_t nx) {
    if (nx != N_STATES) {
        logError(comp, "setContinuousStates: nx = %zu, expected %d.", nx, (int)N_STATES);
        return ST_ERR;
    }
    if (nx > 0 && !x) { logError(comp, "setContinuousStates: x is NULL."); return ST_ERR; }
    for (size_t i = 0; i < nx; i++) {
        if (!isfinite(x[i])) {
            logError(comp, "setContinuousStates: state %zu is not finite.", i);
            return ST_ERR;
        }
    }
    for (size_t i = 0; i < nx; i++) comp->v[STATE_VRS[i]] = x[i];
    comp->isDirty = true;
    return ST_OK;
}

Status getDerivatives(ModelInstance *comp, double dx[], size_t nx) {
    if (nx != N_STATES) {
        logError(comp, "getDerivatives: nx = %zu, expected %d.", nx, (int)N_STATES);
        return ST_ERR;
    }
    if (nx > 0 && !dx) { logError(comp, "getDerivatives: dx is NULL."); return ST_ERR; }
    Status s = updateIfDirty(comp);
    if (s != ST_OK) return s;
    for (size_t i = 0; i < nx; i++) dx[i] = comp->v[DERIVATIVE_VRS[i]];
    return ST_OK;
}

Status setTime(ModelInstance *comp, double t) {
    if (!isfinite(t)) { logError(comp, "setTime: time is not finite."); return ST_ERR; }
    TIME = t;
    comp->isDirty = true;
    return ST_OK;
}

bool requireModelExchange(ModelInstance *comp, const char *f) {
    if (comp->type == IF_MODEL_EXCHANGE) return true;
    logError(comp, "%s: only allowed for a model-exchange instance; this instance was "
             "instantiated for co-simulation.", f);
    return false;
}

Status checkTimeResolution(ModelInstance *comp, const char *who, double rate, double t) {
    const double a = fabs(t);
    const double spacing = nextafter(a, HUGE_VAL) - a;
    if (!(spacing * rate <= TIME_RESOLUTION)) {
        logError(comp, "%s: time %g is too large to resolve the sample period %g s (the "
                 "spacing of doubles there, %g s, exceeds %g of it).", who, t, 1.0 / rate,
                 spacing, TIME_RESOLUTION);
        return ST_ERR;
    }
    return ST_OK;
}

Status checkEventCount(ModelInstance *comp, const char *who, double nEvents) {
    if (!(nEvents <= MAX_EVENTS_PER_STEP)) {
        logError(comp, "%s: the step would need %g sample events, more than the %g allowed "
                 "per call; use shorter communication steps.", who, nEvents,
                 MAX_EVENTS_PER_STEP);
        return ST_ERR;
    }
    return ST_OK;
}

/* ---- FMU state ------------------------------------------------------------ */

typedef struct {
    size_t n;
    unsigned char bytes[];
} Snapshot;

static const char STATE_MAGIC[8] = "SPCCST1";

static void putBool(StateWriter *w, bool b) { unsigned char c = b ? 1 : 0; putBytes(w, &c, 1); }
static bool getBool(StateReader *r) { unsigned char c = 0; getBytes(r, &c, 1); return c != 0; }

/* the layer's part of a snapshot: the FMU's identity, then the instance */
static void saveInstance(ModelInstance *comp, StateWriter *w) {
    const uint32_t tokenLen = (uint32_t)strlen(INSTANTIATION_TOKEN);
    const int32_t type = (int32_t)comp->type, state = (int32_t)comp->state;
    putBytes(w, STATE_MAGIC, sizeof(STATE_MAGIC));
    putBytes(w, &tokenLen, sizeof(tokenLen));
    putBytes(w, INSTANTIATION_TOKEN, tokenLen);
    putBytes(w, &type, sizeof(type));
    putBytes(w, &state, sizeof(state));
    putBytes(w, &comp->startTime, sizeof(double));
    putBytes(w, &comp->stopTime, sizeof(double));
    putBool(w, comp->stopTimeDefined);
    putBytes(w, &comp->tolerance, sizeof(double));
    putBytes(w, comp->v, sizeof(comp->v));
    putBool(w, comp->isDirty);
    putBool(w, comp->nextEventTimeDefined);
    putBytes(w, &comp->nextEventTime, sizeof(double));
    putBool(w, comp->valuesOfContinuousStatesChanged);
    putBool(w, comp->terminateSimulation);
    putBytes(w, &comp->nSteps, sizeof(comp->nSteps));
    model_saveState(comp, w);
}

/* the identity of a snapshot: this FMU's, and an instance of the same interface */
static Status checkIdentity(ModelInstance *comp, StateReader *r, const char *f) {
    char magic[sizeof(STATE_MAGIC)];
    uint32_t tokenLen = 0;
    int32_t type = -1;
    getBytes(r, magic, sizeof(magic));
    getBytes(r, &tokenLen, sizeof(tokenLen));
    if (!r->ok || memcmp(magic, STATE_MAGIC, sizeof(magic)) != 0 ||
        tokenLen != strlen(INSTANTIATION_TOKEN) || r->n - r->pos < tokenLen ||
        memcmp(r->buf + r->pos, INSTANTIATION_TOKEN, tokenLen) != 0) {
        logError(comp, "%s: the FMU state was not saved by this FMU (instantiation token %s).",
                 f, INSTANTIATION_TOKEN);
        return ST_ERR;
    }
    r->pos += tokenLen;
    getBytes(r, &type, sizeof(type));
    if (!r->ok || type != (int32_t)comp->type) {
        logError(comp, "%s: the FMU state belongs to a %s instance, this one is %s.", f,
                 type == IF_CO_SIMULATION ? "co-simulation" : "model-exchange",
                 comp->type == IF_CO_SIMULATION ? "co-simulation" : "model exchange");
        return ST_ERR;
    }
    return ST_OK;
}

static Status restoreInstance(ModelInstance *comp, const unsigned char *bytes, size_t n,
                              const char *f) {
    StateReader r = {bytes, 0, n, true};
    if (checkIdentity(comp, &r, f) != ST_OK) return ST_ERR;
    int32_t state = 0;
    double startTime = 0, stopTime = 0, tolerance = 0, nextEventTime = 0;
    uint64_t nSteps = 0;
    double *v = (double *)malloc(sizeof(comp->v));   /* read whole before anything changes */
    if (!v) { logError(comp, "%s: out of memory.", f); return ST_ERR; }
    getBytes(&r, &state, sizeof(state));
    getBytes(&r, &startTime, sizeof(double));
    getBytes(&r, &stopTime, sizeof(double));
    const bool stopTimeDefined = getBool(&r);
    getBytes(&r, &tolerance, sizeof(double));
    getBytes(&r, v, sizeof(comp->v));
    const bool isDirty = getBool(&r);
    const bool nextEventTimeDefined = getBool(&r);
    getBytes(&r, &nextEventTime, sizeof(double));
    const bool changed = getBool(&r);
    const bool terminate = getBool(&r);
    getBytes(&r, &nSteps, sizeof(nSteps));
    Status st = ST_OK;
    if (!r.ok || !(state & ST_ANY)) {
        logError(comp, "%s: the FMU state is truncated or corrupt.", f);
        st = ST_ERR;
    } else if (model_restoreState(comp, &r) != ST_OK) {
        st = ST_ERR;
    } else if (!r.ok || r.pos != r.n) {
        logError(comp, "%s: the FMU state has %zu bytes, expected %zu.", f, r.n, r.pos);
        st = ST_ERR;
    }
    if (st != ST_OK) { free(v); return st; }
    comp->state = (ModelState)state;
    comp->startTime = startTime;
    comp->stopTime = stopTime;
    comp->stopTimeDefined = stopTimeDefined;
    comp->tolerance = tolerance;
    memcpy(comp->v, v, sizeof(comp->v));
    free(v);
    comp->isDirty = isDirty;
    comp->nextEventTimeDefined = nextEventTimeDefined;
    comp->nextEventTime = nextEventTime;
    comp->valuesOfContinuousStatesChanged = changed;
    comp->terminateSimulation = terminate;
    comp->nSteps = nSteps;
    return ST_OK;
}

Status getState(ModelInstance *comp, void **state) {
    if (!state) { logError(comp, "getFMUState: FMUState is NULL."); return ST_ERR; }
    StateWriter count = {NULL, 0};
    saveInstance(comp, &count);
    Snapshot *s = (Snapshot *)*state;
    if (!s || s->n != count.pos) {      /* FMI: a given state is overwritten */
        Snapshot *t = (Snapshot *)realloc(s, sizeof(Snapshot) + count.pos);
        if (!t) { logError(comp, "getFMUState: out of memory."); return ST_ERR; }
        s = t;
        s->n = count.pos;
    }
    StateWriter w = {s->bytes, 0};
    saveInstance(comp, &w);
    *state = s;
    return ST_OK;
}

Status setState(ModelInstance *comp, const void *state) {
    const Snapshot *s = (const Snapshot *)state;
    if (!s) { logError(comp, "setFMUState: FMUState is NULL."); return ST_ERR; }
    return restoreInstance(comp, s->bytes, s->n, "setFMUState");
}

Status freeState(ModelInstance *comp, void **state) {
    if (!state) { logError(comp, "freeFMUState: FMUState is NULL."); return ST_ERR; }
    free(*state);
    *state = NULL;
    return ST_OK;
}

Status serializedStateSize(ModelInstance *comp, const void *state, size_t *size) {
    if (!state || !size) {
        logError(comp, "serializedFMUStateSize: NULL argument.");
        return ST_ERR;
    }
    *size = ((const Snapshot *)state)->n;
    return ST_OK;
}

Status serializeState(ModelInstance *comp, const void *state, unsigned char bytes[],
                      size_t size) {
    const Snapshot *s = (const Snapshot *)state;
    if (!s || (size > 0 && !bytes)) {
        logError(comp, "serializeFMUState: NULL argument.");
        return ST_ERR;
    }
    if (size != s->n) {
        logError(comp, "serializeFMUState: size %zu, the state has %zu bytes.", size, s->n);
        return ST_ERR;
    }
    memcpy(bytes, s->bytes, s->n);
    return ST_OK;
}

Status deserializeState(ModelInstance *comp, const unsigned char bytes[], size_t size,
                        void **state) {
    if (!state || (size > 0 && !bytes)) {
        logError(comp, "deserializeFMUState: NULL argument.");
        return ST_ERR;
    }
    StateReader r = {bytes, 0, size, true};
    if (checkIdentity(comp, &r, "deserializeFMUState") != ST_OK) return ST_ERR;
    Snapshot *s = (Snapshot *)malloc(sizeof(Snapshot) + size);
    if (!s) { logError(comp, "deserializeFMUState: out of memory."); return ST_ERR; }
    s->n = size;
    memcpy(s->bytes, bytes, size);
    *state = s;
    return ST_OK;
}

/* ---- directional derivatives from partial derivatives (the components) ---------- */

Status refuseDerivative(ModelInstance *comp, const char *f, unsigned vr, const char *what) {
    logError(comp, "%s: value reference %u (%s) is not %s.", f, vr,
             vr < N_VARS ? VARS[vr].name : "unknown", what);
    return ST_ERR;
}

Status productOfPartials(ModelInstance *comp, const char *f, bool adjoint,
                         const unsigned unknowns[], size_t nUnknowns,
                         const unsigned knowns[], size_t nKnowns,
                         const double seed[], double sens[], PartialFn partial) {
    const size_t nSeed = adjoint ? nUnknowns : nKnowns, nSens = adjoint ? nKnowns : nUnknowns;
    if ((nUnknowns > 0 && !unknowns) || (nKnowns > 0 && !knowns) || (nSeed > 0 && !seed) ||
        (nSens > 0 && !sens)) {
        logError(comp, "%s: NULL argument.", f);
        return ST_ERR;
    }
    for (size_t i = 0; i < nSeed; i++) {
        if (!isfinite(seed[i])) { logError(comp, "%s: a seed is not finite.", f); return ST_ERR; }
    }
    logEvaluation(comp, adjoint ? "adjoint derivative" : "directional derivative");
    /* every pair first: a refused one leaves sens untouched */
    for (size_t i = 0; i < nUnknowns; i++) {
        for (size_t j = 0; j < nKnowns; j++) {
            double d;
            if (partial(comp, f, unknowns[i], knowns[j], &d) != ST_OK) return ST_ERR;
        }
    }
    for (size_t k = 0; k < nSens; k++) sens[k] = 0.0;
    for (size_t i = 0; i < nUnknowns; i++) {
        for (size_t j = 0; j < nKnowns; j++) {
            double d = 0.0;
            partial(comp, f, unknowns[i], knowns[j], &d);
            if (adjoint) sens[j] += seed[i] * d;
            else sens[i] += d * seed[j];
        }
    }
    return ST_OK;
}
