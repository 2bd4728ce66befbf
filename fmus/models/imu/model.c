/*
 * softpcc IMU (BNO055-like fusion output), sampled at fs with zero-order hold.
 *
 * Inputs: R (row-major R[1..9], rotation world <- tip) and omega[1..3], the
 * angular velocity of the tip [rad/s], expressed in the world frame
 * (parameter omega_frame = 1, the default, as the plant's tip.wx..wz) or in
 * the tip frame (omega_frame = 0, what a gyroscope measures); world-frame
 * rates are rotated into the tip frame with R^T.  Euler angles, ZYX (yaw-pitch-roll) convention:
 *   R = Rz(yaw) * Ry(pitch) * Rx(roll),
 *   roll = atan2(R32, R33), pitch = -asin(R31), yaw = atan2(R21, R11).
 * Euler rates from body rates (p, q, r) = omega:
 *   roll'  = p + (q sin(roll) + r cos(roll)) tan(pitch)
 *   pitch' = q cos(roll) - r sin(roll)
 *   yaw'   = (q sin(roll) + r cos(roll)) / cos(pitch)
 * Measurement at each sample: value + bias + N(0, std^2), then quantised to
 * the LSB (angles: quant_step, rates: rate_quant_step; 0 disables).  Noise
 * comes from a seeded xoshiro256** stream (6 normals per sample), so the
 * same seed gives the same output bit for bit.
 */
#include <math.h>
#include <stdlib.h>

#include "model.h"
#include "rng.h"

typedef struct {
    Rng rng;
    int64_t k;          /* index of the next sample (64 bits also where long has 32) */
} ImuData;

#define ID ((ImuData *)comp->data)
#define V(vr) (comp->v[vr])

Status model_instantiate(ModelInstance *comp) {
    comp->data = calloc(1, sizeof(ImuData));
    if (!comp->data) { logError(comp, "imu: out of memory"); return ST_ERR; }
    return ST_OK;
}

void model_free(ModelInstance *comp) {
    free(comp->data);
    comp->data = NULL;
}

static double quantise(double x, double q) { return q > 0 ? q * nearbyint(x / q) : x; }

static Status sample(ModelInstance *comp) {
    const double *R = &comp->v[VR_R];
    const double *w = &comp->v[VR_OMEGA];
    double p = w[0], q = w[1], r = w[2];
    if (V(VR_OMEGA_FRAME) > 0.5) {              /* body = R^T * world */
        p = R[0] * w[0] + R[3] * w[1] + R[6] * w[2];
        q = R[1] * w[0] + R[4] * w[1] + R[7] * w[2];
        r = R[2] * w[0] + R[5] * w[1] + R[8] * w[2];
    }
    double e[3], de[3];
    e[0] = atan2(R[7], R[8]);
    e[1] = -asin(clampd(R[6], -1.0, 1.0));
    e[2] = atan2(R[3], R[0]);
    double cp = cos(e[1]);
    if (fabs(cp) < 1e-9) cp = cp < 0 ? -1e-9 : 1e-9;   /* gimbal lock guard */
    const double sr = sin(e[0]), cr = cos(e[0]);
    de[0] = p + (q * sr + r * cr) * sin(e[1]) / cp;
    de[1] = q * cr - r * sr;
    de[2] = (q * sr + r * cr) / cp;
    for (int i = 0; i < 3; i++) {
        const double n1 = rng_normal(&ID->rng), n2 = rng_normal(&ID->rng);
        V(VR_ANGLES + i) = quantise(e[i] + V(VR_BIAS + i) + V(VR_NOISE_STD) * n1, V(VR_QUANT));
        V(VR_RATES + i) = quantise(de[i] + V(VR_RATE_NOISE_STD) * n2, V(VR_RATE_QUANT));
    }
    ID->k++;
    /* finite inputs can still overflow (|R|, |omega| ~ 1e154 and more): a
     * sensor never reports a non-finite measurement with status OK */
    for (int i = 0; i < 3; i++) {
        if (!isfinite(V(VR_ANGLES + i)) || !isfinite(V(VR_RATES + i))) {
            logError(comp, "imu: the measurement at t = %g is not finite (inputs R or omega "
                     "out of range: R must be a rotation matrix).", TIME);
            return ST_ERR;
        }
    }
    return ST_OK;
}

/* sample instants by index, never by accumulation */
static double sampleTime(ModelInstance *comp, int64_t k) {
    return comp->startTime + (double)k / V(VR_FS);
}

Status model_checkStep(ModelInstance *comp, double h) {
    if (checkTimeResolution(comp, "imu", V(VR_FS), TIME + h) != ST_OK) return ST_ERR;
    return checkEventCount(comp, "imu", h * V(VR_FS));
}

Status model_initialize(ModelInstance *comp) {
    if (checkTimeResolution(comp, "imu", V(VR_FS), comp->startTime) != ST_OK) return ST_ERR;
    rng_seed(&ID->rng, (uint64_t)llround(V(VR_SEED)));
    ID->k = 0;
    if (sample(comp) != ST_OK) return ST_ERR;
    comp->nextEventTimeDefined = true;
    comp->nextEventTime = sampleTime(comp, ID->k);
    return ST_OK;
}

Status model_calculateValues(ModelInstance *comp) { (void)comp; return ST_OK; }

Status model_eventUpdate(ModelInstance *comp) {
    /* model exchange may jump the time arbitrarily far: bound the catch-up */
    if (checkTimeResolution(comp, "imu", V(VR_FS), TIME) != ST_OK) return ST_ERR;
    if (checkEventCount(comp, "imu", (TIME - sampleTime(comp, ID->k)) * V(VR_FS)) != ST_OK)
        return ST_ERR;
    while (sampleTime(comp, ID->k) <= TIME + EVENT_EPS)
        if (sample(comp) != ST_OK) return ST_ERR;
    comp->nextEventTimeDefined = true;
    comp->nextEventTime = sampleTime(comp, ID->k);
    return ST_OK;
}

Status model_advance(ModelInstance *comp, double h) { (void)comp; (void)h; return ST_OK; }

Status model_prepareGet(ModelInstance *comp, const unsigned vr[], size_t nvr) {
    (void)comp; (void)vr; (void)nvr;    /* every variable is computed eagerly */
    return ST_OK;
}

/* FMU state: the noise generator and the sample index */
void model_saveState(ModelInstance *comp, StateWriter *w) {
    putBytes(w, ID, sizeof(ImuData));
}

Status model_restoreState(ModelInstance *comp, StateReader *r) {
    ImuData d;
    if (!getBytes(r, &d, sizeof(d))) {
        logError(comp, "imu: the FMU state is truncated.");
        return ST_ERR;
    }
    *ID = d;
    return ST_OK;
}

/* ---- directional derivatives -------------------------------------------------
 * A measurement is held between samples: after initialisation none depends on
 * the inputs at the current instant (a sample is taken once, when it is due, of
 * the inputs then), so every partial derivative is 0.  In initialisation the
 * outputs are the sample at t0 of the current inputs: quantised (quant_step,
 * rate_quant_step > 0, the default), a piecewise-constant function of them
 * whose derivative is 0 (between the quantisation steps, where it exists);
 * unquantised, the derivative through the Euler angles, which this model does
 * not provide (refused). */
static bool inBlock(unsigned vr, unsigned first, unsigned n) {
    return vr >= first && vr < first + n;
}

static Status partial(ModelInstance *comp, const char *f, unsigned unknown, unsigned known,
                      double *d) {
    const bool angle = inBlock(unknown, VR_ANGLES, 3), rate = inBlock(unknown, VR_RATES, 3);
    if (!angle && !rate)
        return refuseDerivative(comp, f, unknown, "an unknown (a measured angle or rate)");
    if (!inBlock(known, VR_R, 9) && !inBlock(known, VR_OMEGA, 3))
        return refuseDerivative(comp, f, known, "a known (an input tip.R* or tip.w*)");
    *d = 0.0;
    if ((comp->state & (ST_INSTANTIATED | ST_INIT)) && !(V(angle ? VR_QUANT : VR_RATE_QUANT) > 0)) {
        logError(comp, "%s: in initialisation the unquantised measurement %s (%s = 0) is the "
                 "sample of the inputs at t0, whose derivative this IMU does not provide.", f,
                 VARS[unknown].name, angle ? "quant_step" : "rate_quant_step");
        return ST_ERR;
    }
    return ST_OK;
}

Status model_directionalDerivative(ModelInstance *comp, const char *f, bool adjoint,
                                   const unsigned unknowns[], size_t nUnknowns,
                                   const unsigned knowns[], size_t nKnowns,
                                   const double seed[], double sens[]) {
    return productOfPartials(comp, f, adjoint, unknowns, nUnknowns, knowns, nKnowns, seed,
                             sens, partial);
}
