/*
 * softpcc FMI layer -- FMI 3.0 API (model exchange and co-simulation in one
 * binary; scheduled execution is not supported).  Every entry point checks
 * its arguments and the instance state, logs problems through the
 * importer's logMessage callback and returns fmi3Error; it never aborts.
 */
#include <math.h>
#include <stdlib.h>
#include <string.h>

#include "model.h"
#include "fmi3Functions.h"

#define C ((ModelInstance *)instance)
#define CHECK(name, allowed)                                             \
    if (!instance) return fmi3Error;                                     \
    if (invalidState(C, name, allowed)) return fmi3Error;
#define RET(s) return (fmi3Status)(s)
/* Model-exchange functions (FMI 3.0 3.2) are not part of the co-simulation
 * state machine: reject them on a co-simulation instance */
#define CHECK_ME(name, allowed)                                          \
    CHECK(name, allowed)                                                 \
    if (!requireModelExchange(C, name)) return fmi3Error;

static fmi3Status notSupported(fmi3Instance instance, const char *f) {
    if (instance) logError(C, "%s is not supported by this FMU.", f);
    return fmi3Error;
}

#define GET_ALLOWED ST_ANY
#define SET_ALLOWED (ST_INSTANTIATED | ST_INIT | ST_EVENT | ST_CONTINUOUS | ST_STEP)

/* ---- inquire version, logging, instantiation ---------------------------- */

const char *fmi3GetVersion(void) { return fmi3Version; }

fmi3Status fmi3SetDebugLogging(fmi3Instance instance, fmi3Boolean loggingOn,
                               size_t nCategories, const fmi3String categories[]) {
    CHECK("fmi3SetDebugLogging", ST_ANY);
    (void)nCategories; (void)categories;
    C->loggingOn = loggingOn;
    return fmi3OK;
}

fmi3Instance fmi3InstantiateModelExchange(fmi3String instanceName, fmi3String instantiationToken,
                                          fmi3String resourcePath, fmi3Boolean visible,
                                          fmi3Boolean loggingOn,
                                          fmi3InstanceEnvironment instanceEnvironment,
                                          fmi3LogMessageCallback logMessage) {
    (void)resourcePath; (void)visible;
    return createInstance(3, IF_MODEL_EXCHANGE, instanceName, instantiationToken, NULL,
                          (Logger3)logMessage, instanceEnvironment, loggingOn);
}

fmi3Instance fmi3InstantiateCoSimulation(fmi3String instanceName, fmi3String instantiationToken,
                                         fmi3String resourcePath, fmi3Boolean visible,
                                         fmi3Boolean loggingOn, fmi3Boolean eventModeUsed,
                                         fmi3Boolean earlyReturnAllowed,
                                         const fmi3ValueReference requiredIntermediateVariables[],
                                         size_t nRequiredIntermediateVariables,
                                         fmi3InstanceEnvironment instanceEnvironment,
                                         fmi3LogMessageCallback logMessage,
                                         fmi3IntermediateUpdateCallback intermediateUpdate) {
    (void)resourcePath; (void)visible; (void)earlyReturnAllowed;
    (void)requiredIntermediateVariables; (void)nRequiredIntermediateVariables;
    (void)intermediateUpdate;
    if (eventModeUsed) {
        if (logMessage)
            logMessage(instanceEnvironment, fmi3Error, "logStatusError",
                       "fmi3InstantiateCoSimulation: event mode is not supported (hasEventMode=false).");
        return NULL;
    }
    return createInstance(3, IF_CO_SIMULATION, instanceName, instantiationToken, NULL,
                          (Logger3)logMessage, instanceEnvironment, loggingOn);
}

fmi3Instance fmi3InstantiateScheduledExecution(fmi3String instanceName,
                                               fmi3String instantiationToken,
                                               fmi3String resourcePath, fmi3Boolean visible,
                                               fmi3Boolean loggingOn,
                                               fmi3InstanceEnvironment instanceEnvironment,
                                               fmi3LogMessageCallback logMessage,
                                               fmi3ClockUpdateCallback clockUpdate,
                                               fmi3LockPreemptionCallback lockPreemption,
                                               fmi3UnlockPreemptionCallback unlockPreemption) {
    (void)instanceName; (void)instantiationToken; (void)resourcePath; (void)visible;
    (void)loggingOn; (void)clockUpdate; (void)lockPreemption; (void)unlockPreemption;
    if (logMessage)
        logMessage(instanceEnvironment, fmi3Error, "logStatusError",
                   "fmi3InstantiateScheduledExecution: scheduled execution is not supported.");
    return NULL;
}

void fmi3FreeInstance(fmi3Instance instance) { freeInstance(C); }

/* ---- initialization, termination, reset ---------------------------------- */

fmi3Status fmi3EnterInitializationMode(fmi3Instance instance, fmi3Boolean toleranceDefined,
                                       fmi3Float64 tolerance, fmi3Float64 startTime,
                                       fmi3Boolean stopTimeDefined, fmi3Float64 stopTime) {
    CHECK("fmi3EnterInitializationMode", ST_INSTANTIATED);
    C->tolerance = toleranceDefined ? tolerance : 0.0;
    RET(enterInitialization(C, startTime, stopTimeDefined, stopTime));
}

fmi3Status fmi3ExitInitializationMode(fmi3Instance instance) {
    CHECK("fmi3ExitInitializationMode", ST_INIT);
    RET(exitInitialization(C));
}

fmi3Status fmi3EnterEventMode(fmi3Instance instance) {
    CHECK("fmi3EnterEventMode", ST_EVENT | ST_CONTINUOUS);
    C->state = ST_EVENT;
    return fmi3OK;
}

fmi3Status fmi3Terminate(fmi3Instance instance) {
    CHECK("fmi3Terminate", ST_EVENT | ST_CONTINUOUS | ST_STEP | ST_STEP_FAILED);
    C->state = ST_TERMINATED;
    return fmi3OK;
}

fmi3Status fmi3Reset(fmi3Instance instance) {
    CHECK("fmi3Reset", ST_ANY);
    RET(resetInstance(C));
}

/* ---- getters and setters ------------------------------------------------- */

fmi3Status fmi3GetFloat64(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                          size_t nValueReferences, fmi3Float64 values[], size_t nValues) {
    CHECK("fmi3GetFloat64", GET_ALLOWED);
    if (nValues != nValueReferences) {
        logError(C, "fmi3GetFloat64: nValues = %zu, expected %zu (all variables are scalars).",
                 nValues, nValueReferences);
        return fmi3Error;
    }
    RET(getFloat64(C, valueReferences, nValueReferences, values));
}

fmi3Status fmi3SetFloat64(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                          size_t nValueReferences, const fmi3Float64 values[], size_t nValues) {
    CHECK("fmi3SetFloat64", SET_ALLOWED);
    if (nValues != nValueReferences) {
        logError(C, "fmi3SetFloat64: nValues = %zu, expected %zu (all variables are scalars).",
                 nValues, nValueReferences);
        return fmi3Error;
    }
    RET(setFloat64(C, valueReferences, nValueReferences, values));
}

/* The other types have no variables in these FMUs: no value reference is theirs. */
static fmi3Status noVariables(fmi3Instance instance, const char *f, size_t nvr) {
    if (!instance) return fmi3Error;
    if (nvr == 0) return fmi3OK;
    logError(C, "%s: this FMU has no variables of this type (unknown value reference).", f);
    return fmi3Error;
}

#define NO_GETTER(NAME, T)                                                                     \
    fmi3Status NAME(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr,          \
                    T values[], size_t nValues) {                                              \
        (void)vr; (void)values; (void)nValues;                                                 \
        return noVariables(instance, #NAME, nvr);                                              \
    }
#define NO_SETTER(NAME, T)                                                                     \
    fmi3Status NAME(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr,          \
                    const T values[], size_t nValues) {                                        \
        (void)vr; (void)values; (void)nValues;                                                 \
        return noVariables(instance, #NAME, nvr);                                              \
    }

/* Int32, Int64 (enumerations) and Boolean variables, stored as doubles */
#define TYPED_GETTER(NAME, T, VT)                                                              \
    fmi3Status NAME(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr,          \
                    T values[], size_t nValues) {                                              \
        CHECK(#NAME, GET_ALLOWED);                                                             \
        if (nValues != nvr) {                                                                  \
            logError(C, "%s: nValues = %zu, expected %zu (all variables are scalars).", #NAME, \
                     nValues, nvr);                                                            \
            return fmi3Error;                                                                  \
        }                                                                                      \
        if (nvr == 0) return fmi3OK;                                                           \
        if (!vr || !values) { logError(C, "%s: NULL argument.", #NAME); return fmi3Error; }    \
        double *tmp = (double *)malloc(nvr * sizeof(double));                                  \
        if (!tmp) { logError(C, "%s: out of memory.", #NAME); return fmi3Error; }              \
        Status s = getValues(C, #NAME, VT, vr, nvr, tmp);                                      \
        for (size_t i = 0; s == ST_OK && i < nvr; i++) values[i] = (T)tmp[i];                  \
        free(tmp);                                                                             \
        RET(s);                                                                                \
    }
#define TYPED_SETTER(NAME, T, VT)                                                              \
    fmi3Status NAME(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr,          \
                    const T values[], size_t nValues) {                                        \
        CHECK(#NAME, SET_ALLOWED);                                                             \
        if (nValues != nvr) {                                                                  \
            logError(C, "%s: nValues = %zu, expected %zu (all variables are scalars).", #NAME, \
                     nValues, nvr);                                                            \
            return fmi3Error;                                                                  \
        }                                                                                      \
        if (nvr == 0) return fmi3OK;                                                           \
        if (!vr || !values) { logError(C, "%s: NULL argument.", #NAME); return fmi3Error; }    \
        double *tmp = (double *)malloc(nvr * sizeof(double));                                  \
        if (!tmp) { logError(C, "%s: out of memory.", #NAME); return fmi3Error; }              \
        for (size_t i = 0; i < nvr; i++) tmp[i] = (double)values[i];                           \
        Status s = setValues(C, #NAME, VT, vr, nvr, tmp);                                      \
        free(tmp);                                                                             \
        RET(s);                                                                                \
    }

TYPED_GETTER(fmi3GetInt32, fmi3Int32, T_INT32)
TYPED_GETTER(fmi3GetInt64, fmi3Int64, T_ENUMERATION)
TYPED_GETTER(fmi3GetBoolean, fmi3Boolean, T_BOOLEAN)
TYPED_SETTER(fmi3SetInt32, fmi3Int32, T_INT32)
TYPED_SETTER(fmi3SetInt64, fmi3Int64, T_ENUMERATION)
TYPED_SETTER(fmi3SetBoolean, fmi3Boolean, T_BOOLEAN)

NO_GETTER(fmi3GetFloat32, fmi3Float32)
NO_GETTER(fmi3GetInt8, fmi3Int8)
NO_GETTER(fmi3GetUInt8, fmi3UInt8)
NO_GETTER(fmi3GetInt16, fmi3Int16)
NO_GETTER(fmi3GetUInt16, fmi3UInt16)
NO_GETTER(fmi3GetUInt32, fmi3UInt32)
NO_GETTER(fmi3GetUInt64, fmi3UInt64)
NO_GETTER(fmi3GetString, fmi3String)
NO_SETTER(fmi3SetFloat32, fmi3Float32)
NO_SETTER(fmi3SetInt8, fmi3Int8)
NO_SETTER(fmi3SetUInt8, fmi3UInt8)
NO_SETTER(fmi3SetInt16, fmi3Int16)
NO_SETTER(fmi3SetUInt16, fmi3UInt16)
NO_SETTER(fmi3SetUInt32, fmi3UInt32)
NO_SETTER(fmi3SetUInt64, fmi3UInt64)
NO_SETTER(fmi3SetString, fmi3String)

fmi3Status fmi3GetBinary(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr,
                         size_t valueSizes[], fmi3Binary values[], size_t nValues) {
    (void)vr; (void)valueSizes; (void)values; (void)nValues;
    return noVariables(instance, "fmi3GetBinary", nvr);
}
fmi3Status fmi3SetBinary(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr,
                         const size_t valueSizes[], const fmi3Binary values[], size_t nValues) {
    (void)vr; (void)valueSizes; (void)values; (void)nValues;
    return noVariables(instance, "fmi3SetBinary", nvr);
}
fmi3Status fmi3GetClock(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr,
                        fmi3Clock values[]) {
    (void)vr; (void)values; return noVariables(instance, "fmi3GetClock", nvr);
}
fmi3Status fmi3SetClock(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr,
                        const fmi3Clock values[]) {
    (void)vr; (void)values; return noVariables(instance, "fmi3SetClock", nvr);
}

/* ---- unsupported optional features --------------------------------------- */

fmi3Status fmi3GetNumberOfVariableDependencies(fmi3Instance instance, fmi3ValueReference vr,
                                               size_t *n) {
    (void)vr; (void)n; return notSupported(instance, "fmi3GetNumberOfVariableDependencies");
}
fmi3Status fmi3GetVariableDependencies(fmi3Instance instance, fmi3ValueReference dependent,
                                       size_t elementIndicesOfDependent[],
                                       fmi3ValueReference independents[],
                                       size_t elementIndicesOfIndependents[],
                                       fmi3DependencyKind dependencyKinds[], size_t n) {
    (void)dependent; (void)elementIndicesOfDependent; (void)independents;
    (void)elementIndicesOfIndependents; (void)dependencyKinds; (void)n;
    return notSupported(instance, "fmi3GetVariableDependencies");
}
/* FMU state (FMI 3.0 2.2.6.4): a snapshot of the whole instance (common.c) */
fmi3Status fmi3GetFMUState(fmi3Instance instance, fmi3FMUState *s) {
    CHECK("fmi3GetFMUState", ST_ANY);
    RET(getState(C, (void **)s));
}
fmi3Status fmi3SetFMUState(fmi3Instance instance, fmi3FMUState s) {
    CHECK("fmi3SetFMUState", ST_ANY);
    RET(setState(C, s));
}
fmi3Status fmi3FreeFMUState(fmi3Instance instance, fmi3FMUState *s) {
    CHECK("fmi3FreeFMUState", ST_ANY);
    RET(freeState(C, (void **)s));
}
fmi3Status fmi3SerializedFMUStateSize(fmi3Instance instance, fmi3FMUState s, size_t *size) {
    CHECK("fmi3SerializedFMUStateSize", ST_ANY);
    RET(serializedStateSize(C, s, size));
}
fmi3Status fmi3SerializeFMUState(fmi3Instance instance, fmi3FMUState s, fmi3Byte b[],
                                 size_t size) {
    CHECK("fmi3SerializeFMUState", ST_ANY);
    RET(serializeState(C, s, (unsigned char *)b, size));
}
fmi3Status fmi3DeserializeFMUState(fmi3Instance instance, const fmi3Byte b[], size_t size,
                                   fmi3FMUState *s) {
    CHECK("fmi3DeserializeFMUState", ST_ANY);
    RET(deserializeState(C, (const unsigned char *)b, size, (void **)s));
}
/* FMI 3.0 2.2.11: J seed (directional) and seed^T J (adjoint) for the unknowns
 * (outputs, derivatives) w.r.t. the knowns (states, inputs, parameters), by the
 * model (model_directionalDerivative); all variables are scalars, so nSeed = nKnowns
 * (directional) or nUnknowns (adjoint) */
static fmi3Status derivative(fmi3Instance instance, const char *f, bool adjoint,
                             const fmi3ValueReference u[], size_t nu,
                             const fmi3ValueReference k[], size_t nk,
                             const fmi3Float64 seed[], size_t ns, fmi3Float64 sens[],
                             size_t nsens) {
#ifdef PROVIDES_DIRECTIONAL_DERIVATIVES
    CHECK(f, ST_INIT | ST_EVENT | ST_CONTINUOUS | ST_STEP | ST_STEP_FAILED | ST_TERMINATED);
    const size_t wantSeed = adjoint ? nu : nk, wantSens = adjoint ? nk : nu;
    if (ns != wantSeed || nsens != wantSens) {
        logError(C, "%s: nSeed = %zu and nSensitivity = %zu, expected %zu and %zu (all "
                 "variables are scalars).", f, ns, nsens, wantSeed, wantSens);
        return fmi3Error;
    }
    RET(model_directionalDerivative(C, f, adjoint, u, nu, k, nk, seed, sens));
#else
    (void)adjoint; (void)u; (void)nu; (void)k; (void)nk; (void)seed; (void)ns; (void)sens;
    (void)nsens;
    return notSupported(instance, f);
#endif
}

fmi3Status fmi3GetDirectionalDerivative(fmi3Instance instance, const fmi3ValueReference u[],
                                        size_t nu, const fmi3ValueReference k[], size_t nk,
                                        const fmi3Float64 seed[], size_t ns,
                                        fmi3Float64 sens[], size_t nsens) {
    return derivative(instance, "fmi3GetDirectionalDerivative", false, u, nu, k, nk, seed, ns,
                      sens, nsens);
}
fmi3Status fmi3GetAdjointDerivative(fmi3Instance instance, const fmi3ValueReference u[],
                                    size_t nu, const fmi3ValueReference k[], size_t nk,
                                    const fmi3Float64 seed[], size_t ns, fmi3Float64 sens[],
                                    size_t nsens) {
    return derivative(instance, "fmi3GetAdjointDerivative", true, u, nu, k, nk, seed, ns,
                      sens, nsens);
}
fmi3Status fmi3EnterConfigurationMode(fmi3Instance instance) {
    return notSupported(instance, "fmi3EnterConfigurationMode");
}
fmi3Status fmi3ExitConfigurationMode(fmi3Instance instance) {
    return notSupported(instance, "fmi3ExitConfigurationMode");
}
fmi3Status fmi3GetIntervalDecimal(fmi3Instance instance, const fmi3ValueReference vr[],
                                  size_t nvr, fmi3Float64 intervals[],
                                  fmi3IntervalQualifier qualifiers[]) {
    (void)vr; (void)intervals; (void)qualifiers;
    return noVariables(instance, "fmi3GetIntervalDecimal", nvr);
}
fmi3Status fmi3GetIntervalFraction(fmi3Instance instance, const fmi3ValueReference vr[],
                                   size_t nvr, fmi3UInt64 counters[], fmi3UInt64 resolutions[],
                                   fmi3IntervalQualifier qualifiers[]) {
    (void)vr; (void)counters; (void)resolutions; (void)qualifiers;
    return noVariables(instance, "fmi3GetIntervalFraction", nvr);
}
fmi3Status fmi3GetShiftDecimal(fmi3Instance instance, const fmi3ValueReference vr[],
                               size_t nvr, fmi3Float64 shifts[]) {
    (void)vr; (void)shifts; return noVariables(instance, "fmi3GetShiftDecimal", nvr);
}
fmi3Status fmi3GetShiftFraction(fmi3Instance instance, const fmi3ValueReference vr[],
                                size_t nvr, fmi3UInt64 counters[], fmi3UInt64 resolutions[]) {
    (void)vr; (void)counters; (void)resolutions;
    return noVariables(instance, "fmi3GetShiftFraction", nvr);
}
fmi3Status fmi3SetIntervalDecimal(fmi3Instance instance, const fmi3ValueReference vr[],
                                  size_t nvr, const fmi3Float64 intervals[]) {
    (void)vr; (void)intervals; return noVariables(instance, "fmi3SetIntervalDecimal", nvr);
}
fmi3Status fmi3SetIntervalFraction(fmi3Instance instance, const fmi3ValueReference vr[],
                                   size_t nvr, const fmi3UInt64 counters[],
                                   const fmi3UInt64 resolutions[]) {
    (void)vr; (void)counters; (void)resolutions;
    return noVariables(instance, "fmi3SetIntervalFraction", nvr);
}
fmi3Status fmi3SetShiftDecimal(fmi3Instance instance, const fmi3ValueReference vr[],
                               size_t nvr, const fmi3Float64 shifts[]) {
    (void)vr; (void)shifts; return noVariables(instance, "fmi3SetShiftDecimal", nvr);
}
fmi3Status fmi3SetShiftFraction(fmi3Instance instance, const fmi3ValueReference vr[],
                                size_t nvr, const fmi3UInt64 counters[],
                                const fmi3UInt64 resolutions[]) {
    (void)vr; (void)counters; (void)resolutions;
    return noVariables(instance, "fmi3SetShiftFraction", nvr);
}
fmi3Status fmi3ActivateModelPartition(fmi3Instance instance, fmi3ValueReference clockReference,
                                      fmi3Float64 activationTime) {
    (void)clockReference; (void)activationTime;
    return notSupported(instance, "fmi3ActivateModelPartition");
}

/* ---- discrete states (model exchange) ------------------------------------ */

fmi3Status fmi3EvaluateDiscreteStates(fmi3Instance instance) {
    CHECK("fmi3EvaluateDiscreteStates", ST_EVENT);
    return fmi3OK;
}

fmi3Status fmi3UpdateDiscreteStates(fmi3Instance instance, fmi3Boolean *discreteStatesNeedUpdate,
                                    fmi3Boolean *terminateSimulation,
                                    fmi3Boolean *nominalsOfContinuousStatesChanged,
                                    fmi3Boolean *valuesOfContinuousStatesChanged,
                                    fmi3Boolean *nextEventTimeDefined,
                                    fmi3Float64 *nextEventTime) {
    CHECK("fmi3UpdateDiscreteStates", ST_EVENT);
    Status s = eventUpdate(C);
    if (discreteStatesNeedUpdate) *discreteStatesNeedUpdate = false;
    if (terminateSimulation) *terminateSimulation = C->terminateSimulation;
    if (nominalsOfContinuousStatesChanged) *nominalsOfContinuousStatesChanged = false;
    if (valuesOfContinuousStatesChanged)
        *valuesOfContinuousStatesChanged = C->valuesOfContinuousStatesChanged;
    if (nextEventTimeDefined) *nextEventTimeDefined = C->nextEventTimeDefined;
    if (nextEventTime) *nextEventTime = C->nextEventTime;
    RET(s);
}

fmi3Status fmi3EnterContinuousTimeMode(fmi3Instance instance) {
    CHECK_ME("fmi3EnterContinuousTimeMode", ST_EVENT);
    C->state = ST_CONTINUOUS;
    return fmi3OK;
}

fmi3Status fmi3CompletedIntegratorStep(fmi3Instance instance,
                                       fmi3Boolean noSetFMUStatePriorToCurrentPoint,
                                       fmi3Boolean *enterEventMode,
                                       fmi3Boolean *terminateSimulation) {
    CHECK_ME("fmi3CompletedIntegratorStep", ST_CONTINUOUS);
    (void)noSetFMUStatePriorToCurrentPoint;
    if (!enterEventMode || !terminateSimulation) {
        logError(C, "fmi3CompletedIntegratorStep: NULL argument.");
        return fmi3Error;
    }
    *enterEventMode = false;
    *terminateSimulation = false;
    return fmi3OK;
}

fmi3Status fmi3SetTime(fmi3Instance instance, fmi3Float64 time) {
    CHECK_ME("fmi3SetTime", ST_EVENT | ST_CONTINUOUS);
    RET(setTime(C, time));
}

fmi3Status fmi3SetContinuousStates(fmi3Instance instance, const fmi3Float64 x[], size_t nx) {
    CHECK_ME("fmi3SetContinuousStates", ST_CONTINUOUS | ST_EVENT);
    RET(setContinuousStates(C, x, nx));
}

fmi3Status fmi3GetContinuousStateDerivatives(fmi3Instance instance, fmi3Float64 dx[], size_t nx) {
    CHECK_ME("fmi3GetContinuousStateDerivatives",
          ST_INIT | ST_EVENT | ST_CONTINUOUS | ST_TERMINATED | ST_ERROR);
    RET(getDerivatives(C, dx, nx));
}

fmi3Status fmi3GetEventIndicators(fmi3Instance instance, fmi3Float64 z[], size_t nz) {
    CHECK_ME("fmi3GetEventIndicators", ST_INIT | ST_EVENT | ST_CONTINUOUS | ST_TERMINATED | ST_ERROR);
    (void)z;
    if (nz != 0) {
        logError(C, "fmi3GetEventIndicators: nz = %zu, this FMU has no event indicators.", nz);
        return fmi3Error;
    }
    return fmi3OK;
}

fmi3Status fmi3GetContinuousStates(fmi3Instance instance, fmi3Float64 x[], size_t nx) {
    CHECK_ME("fmi3GetContinuousStates", ST_INIT | ST_EVENT | ST_CONTINUOUS | ST_TERMINATED | ST_ERROR);
    RET(getContinuousStates(C, x, nx));
}

fmi3Status fmi3GetNominalsOfContinuousStates(fmi3Instance instance, fmi3Float64 nominals[],
                                             size_t nx) {
    CHECK_ME("fmi3GetNominalsOfContinuousStates", ST_ANY);
    if (nx != N_STATES || (nx > 0 && !nominals)) {
        logError(C, "fmi3GetNominalsOfContinuousStates: nx = %zu, expected %d.", nx, (int)N_STATES);
        return fmi3Error;
    }
    for (size_t i = 0; i < nx; i++) nominals[i] = STATE_NOMINALS[i];
    return fmi3OK;
}

fmi3Status fmi3GetNumberOfEventIndicators(fmi3Instance instance, size_t *n) {
    CHECK_ME("fmi3GetNumberOfEventIndicators", ST_ANY);
    if (!n) { logError(C, "fmi3GetNumberOfEventIndicators: NULL argument."); return fmi3Error; }
    *n = 0;
    return fmi3OK;
}

fmi3Status fmi3GetNumberOfContinuousStates(fmi3Instance instance, size_t *n) {
    CHECK_ME("fmi3GetNumberOfContinuousStates", ST_ANY);
    if (!n) { logError(C, "fmi3GetNumberOfContinuousStates: NULL argument."); return fmi3Error; }
    *n = N_STATES;
    return fmi3OK;
}

/* ---- co-simulation ------------------------------------------------------- */

fmi3Status fmi3EnterStepMode(fmi3Instance instance) {
    /* FMI 3.0 4.2: Event Mode -> Step Mode.  This FMU has no Event Mode in
     * co-simulation (hasEventMode="false"; fmi3ExitInitializationMode enters
     * Step Mode directly), so there is no state from which this call is valid. */
    if (!instance) return fmi3Error;
    logError(C, "fmi3EnterStepMode: only allowed in Event Mode, which this FMU does not have "
             "(hasEventMode=\"false\"); the instance is %s.",
             C->state == ST_STEP ? "already in Step Mode" : "not in Event Mode");
    return fmi3Error;
}

fmi3Status fmi3GetOutputDerivatives(fmi3Instance instance, const fmi3ValueReference vr[],
                                    size_t nvr, const fmi3Int32 orders[], fmi3Float64 values[],
                                    size_t nValues) {
    (void)vr; (void)nvr; (void)orders; (void)values; (void)nValues;
    return notSupported(instance, "fmi3GetOutputDerivatives");
}

fmi3Status fmi3DoStep(fmi3Instance instance, fmi3Float64 currentCommunicationPoint,
                      fmi3Float64 communicationStepSize,
                      fmi3Boolean noSetFMUStatePriorToCurrentPoint,
                      fmi3Boolean *eventHandlingNeeded, fmi3Boolean *terminateSimulation,
                      fmi3Boolean *earlyReturn, fmi3Float64 *lastSuccessfulTime) {
    CHECK("fmi3DoStep", ST_STEP);
    (void)noSetFMUStatePriorToCurrentPoint;
    if (C->type != IF_CO_SIMULATION) {
        logError(C, "fmi3DoStep: instance was not instantiated for co-simulation.");
        return fmi3Error;
    }
    Status s = doStep(C, currentCommunicationPoint, communicationStepSize);
    if (eventHandlingNeeded) *eventHandlingNeeded = false;
    if (terminateSimulation) *terminateSimulation = false;
    if (earlyReturn) *earlyReturn = false;
    if (lastSuccessfulTime) *lastSuccessfulTime = C->v[0];
    RET(s);
}
