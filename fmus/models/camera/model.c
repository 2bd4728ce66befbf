/*
 * softpcc camera (OpenMV-like marker tracker), N_MK markers.
 *
 * A frame is captured at t0 + k/fps: each marker inside the field of view is
 * measured as its true position plus N(0, noise_std^2) per coordinate; the
 * frame is delivered `latency` seconds later (time event) and held (ZOH).
 * A marker outside the field of view is reported lost: visible = 0 and its
 * last measured position is held.  Field of view (fov_type):
 *   0: axis-aligned box [box_xmin, box_xmax] x [box_ymin, box_ymax] x [box_zmin, box_zmax]
 *   1: cone with apex cam_pos, axis cam_axis, half angle cone_half_angle and
 *      range cone_range.
 * Until the first frame is delivered the outputs hold the noise-free
 * positions at t0 (visible per the field of view).  Noise comes from a
 * seeded xoshiro256** stream (3 normals per marker per frame).
 */
#include <math.h>
#include <stdlib.h>
#include <string.h>

#include "model.h"
#include "rng.h"

#define FRAME_LEN (4 * N_MK)   /* x, y, z per marker, then visible per marker */

typedef struct {
    Rng rng;
    int64_t k;          /* index of the next capture (64 bits also where long has 32) */
    size_t cap, head, count;
    double *release;    /* cap release times */
    double *frames;     /* cap * FRAME_LEN */
} CamData;

#define CD ((CamData *)comp->data)
#define V(vr) (comp->v[vr])

Status model_instantiate(ModelInstance *comp) {
    comp->data = calloc(1, sizeof(CamData));
    if (!comp->data) { logError(comp, "camera: out of memory"); return ST_ERR; }
    return ST_OK;
}

void model_free(ModelInstance *comp) {
    if (!comp->data) return;
    free(CD->release);
    free(CD->frames);
    free(comp->data);
    comp->data = NULL;
}

static bool inView(ModelInstance *comp, const double *x) {
    if (V(VR_FOV_TYPE) < 0.5) {
        for (int j = 0; j < 3; j++)
            if (x[j] < V(VR_BOX + 2 * j) || x[j] > V(VR_BOX + 2 * j + 1)) return false;
        return true;
    }
    double d[3], a[3], na = 0, nd = 0, along = 0;
    for (int j = 0; j < 3; j++) {
        d[j] = x[j] - V(VR_CAM_POS + j);
        a[j] = V(VR_CAM_AXIS + j);
        na += a[j] * a[j];
        nd += d[j] * d[j];
    }
    na = sqrt(na); nd = sqrt(nd);
    for (int j = 0; j < 3; j++) along += d[j] * a[j] / na;
    if (nd > V(VR_CONE_RANGE)) return false;
    if (nd == 0) return true;
    return along >= nd * cos(V(VR_CONE_HALF_ANGLE));
}

/* capture instants by index, never by accumulation */
static double captureTime(ModelInstance *comp, int64_t k) {
    return comp->startTime + (double)k / V(VR_FPS);
}

Status model_checkStep(ModelInstance *comp, double h) {
    if (checkTimeResolution(comp, "camera", V(VR_FPS), TIME + h) != ST_OK) return ST_ERR;
    /* one capture and one delivery per frame */
    return checkEventCount(comp, "camera", 2.0 * h * V(VR_FPS));
}

static void deliver(ModelInstance *comp, const double *f) {
    for (int i = 0; i < N_MK; i++) {
        const bool vis = f[3 * N_MK + i] > 0.5;
        V(VR_VISIBLE + i) = vis ? 1.0 : 0.0;
        if (vis) for (int j = 0; j < 3; j++) V(VR_MEAS + 3 * i + j) = f[3 * i + j];
    }
}

static void capture(ModelInstance *comp) {
    CamData *d = CD;
    if (d->count == d->cap) {           /* cannot happen with cap > latency*fps; be safe */
        deliver(comp, &d->frames[d->head * FRAME_LEN]);
        d->head = (d->head + 1) % d->cap;
        d->count--;
    }
    const size_t slot = (d->head + d->count) % d->cap;
    double *f = &d->frames[slot * FRAME_LEN];
    const double sd = V(VR_NOISE_STD);
    for (int i = 0; i < N_MK; i++) {
        const double *x = &comp->v[VR_POS + 3 * i];
        for (int j = 0; j < 3; j++) f[3 * i + j] = x[j] + sd * rng_normal(&d->rng);
        f[3 * N_MK + i] = inView(comp, x) ? 1.0 : 0.0;
    }
    d->release[slot] = captureTime(comp, d->k) + V(VR_LATENCY);
    d->count++;
    d->k++;
}

static void scheduleNext(ModelInstance *comp) {
    double t = captureTime(comp, CD->k);
    if (CD->count > 0 && CD->release[CD->head] < t) t = CD->release[CD->head];
    comp->nextEventTimeDefined = true;
    comp->nextEventTime = t;
}

static Status process(ModelInstance *comp) {
    CamData *d = CD;
    /* model exchange may jump the time arbitrarily far: bound the catch-up */
    if (checkTimeResolution(comp, "camera", V(VR_FPS), TIME) != ST_OK) return ST_ERR;
    if (checkEventCount(comp, "camera", 2.0 * (TIME - captureTime(comp, d->k)) * V(VR_FPS))
        != ST_OK) return ST_ERR;
    for (;;) {
        bool progressed = false;
        if (captureTime(comp, d->k) <= TIME + EVENT_EPS) { capture(comp); progressed = true; }
        while (d->count > 0 && d->release[d->head] <= TIME + EVENT_EPS) {
            deliver(comp, &d->frames[d->head * FRAME_LEN]);
            d->head = (d->head + 1) % d->cap;
            d->count--;
            progressed = true;
        }
        if (!progressed) break;
    }
    scheduleNext(comp);
    return ST_OK;
}

Status model_initialize(ModelInstance *comp) {
    CamData *d = CD;
    if (V(VR_FOV_TYPE) != 0.0 && V(VR_FOV_TYPE) != 1.0) {
        logError(comp, "camera: fov_type must be 0 (box) or 1 (cone), not %g.", V(VR_FOV_TYPE));
        return ST_ERR;
    }
    for (int j = 0; j < 3; j++) {
        if (!(V(VR_BOX + 2 * j) <= V(VR_BOX + 2 * j + 1))) {
            logError(comp, "camera: field-of-view box is empty along axis %d.", j + 1);
            return ST_ERR;
        }
    }
    const double na = sqrt(V(VR_CAM_AXIS) * V(VR_CAM_AXIS) + V(VR_CAM_AXIS + 1) * V(VR_CAM_AXIS + 1) +
                           V(VR_CAM_AXIS + 2) * V(VR_CAM_AXIS + 2));
    if (!(na > 0)) { logError(comp, "camera: cam_axis must not be zero."); return ST_ERR; }
    if (checkTimeResolution(comp, "camera", V(VR_FPS), comp->startTime) != ST_OK) return ST_ERR;
    const size_t cap = (size_t)ceil(V(VR_LATENCY) * V(VR_FPS) + 1e-9) + 2;
    free(d->release); free(d->frames);
    d->release = (double *)malloc(cap * sizeof(double));
    d->frames = (double *)malloc(cap * FRAME_LEN * sizeof(double));
    if (!d->release || !d->frames) { logError(comp, "camera: out of memory."); return ST_ERR; }
    d->cap = cap; d->head = 0; d->count = 0; d->k = 0;
    rng_seed(&d->rng, (uint64_t)llround(V(VR_SEED)));
    for (int i = 0; i < N_MK; i++) {
        const double *x = &comp->v[VR_POS + 3 * i];
        for (int j = 0; j < 3; j++) V(VR_MEAS + 3 * i + j) = x[j];
        V(VR_VISIBLE + i) = inView(comp, x) ? 1.0 : 0.0;
    }
    return process(comp);               /* capture at t0 (delivered now if latency = 0) */
}

Status model_calculateValues(ModelInstance *comp) { (void)comp; return ST_OK; }

Status model_eventUpdate(ModelInstance *comp) { return process(comp); }

Status model_advance(ModelInstance *comp, double h) { (void)comp; (void)h; return ST_OK; }

Status model_prepareGet(ModelInstance *comp, const unsigned vr[], size_t nvr) {
    (void)comp; (void)vr; (void)nvr;    /* every variable is computed eagerly */
    return ST_OK;
}

/* FMU state: the noise generator, the capture index and the frames in flight
 * (the latency queue: its capacity, head, count, release times and frames) */
void model_saveState(ModelInstance *comp, StateWriter *w) {
    const CamData *d = CD;
    const uint64_t cap = d->release ? (uint64_t)d->cap : 0, head = d->head, count = d->count;
    putBytes(w, &d->rng, sizeof(d->rng));
    putBytes(w, &d->k, sizeof(d->k));
    putBytes(w, &cap, sizeof(cap));
    putBytes(w, &head, sizeof(head));
    putBytes(w, &count, sizeof(count));
    if (cap) {
        putBytes(w, d->release, (size_t)cap * sizeof(double));
        putBytes(w, d->frames, (size_t)cap * FRAME_LEN * sizeof(double));
    }
}

Status model_restoreState(ModelInstance *comp, StateReader *r) {
    CamData *d = CD;
    Rng rng;
    int64_t k = 0;
    uint64_t cap = 0, head = 0, count = 0;
    getBytes(r, &rng, sizeof(rng));
    getBytes(r, &k, sizeof(k));
    getBytes(r, &cap, sizeof(cap));
    getBytes(r, &head, sizeof(head));
    getBytes(r, &count, sizeof(count));
    if (!r->ok || cap > 100000000 || (cap && (head >= cap || count > cap)) ||
        r->n - r->pos != (size_t)cap * (1 + FRAME_LEN) * sizeof(double)) {
        logError(comp, "camera: the FMU state's frame queue does not fit.");
        return ST_ERR;
    }
    double *release = NULL, *frames = NULL;
    if (cap) {
        release = (double *)malloc((size_t)cap * sizeof(double));
        frames = (double *)malloc((size_t)cap * FRAME_LEN * sizeof(double));
        if (!release || !frames) {
            free(release); free(frames);
            logError(comp, "camera: out of memory.");
            return ST_ERR;
        }
        getBytes(r, release, (size_t)cap * sizeof(double));
        getBytes(r, frames, (size_t)cap * FRAME_LEN * sizeof(double));
    }
    free(d->release); free(d->frames);
    d->release = release; d->frames = frames;
    d->rng = rng; d->k = k;
    d->cap = (size_t)cap; d->head = (size_t)head; d->count = (size_t)count;
    return ST_OK;
}

/* ---- directional derivatives -------------------------------------------------
 * After initialisation a delivered frame is held until the next: no output
 * depends on the inputs at the current instant (a frame is captured once, when
 * due, of the positions then, and delivered `latency` later), so every partial
 * derivative is 0.  In initialisation each measured coordinate is its marker's
 * position at t0 (with latency 0 plus the frame's noise, which does not depend
 * on it): the identity on its own coordinate.  The visibility flags are Booleans:
 * no derivative (FMI defines them for real variables only), refused. */
static Status partial(ModelInstance *comp, const char *f, unsigned unknown, unsigned known,
                      double *d) {
    const bool meas = unknown >= VR_MEAS && unknown < VR_MEAS + 3 * N_MK;
    if (!meas)
        return refuseDerivative(comp, f, unknown, "an unknown (a measured position)");
    if (!(known >= VR_POS && known < VR_POS + 3 * N_MK))
        return refuseDerivative(comp, f, known, "a known (an input seg<i>.end.x|y|z)");
    const bool init = (comp->state & (ST_INSTANTIATED | ST_INIT)) != 0;
    *d = init && meas && unknown - VR_MEAS == known - VR_POS ? 1.0 : 0.0;
    return ST_OK;
}

Status model_directionalDerivative(ModelInstance *comp, const char *f, bool adjoint,
                                   const unsigned unknowns[], size_t nUnknowns,
                                   const unsigned knowns[], size_t nKnowns,
                                   const double seed[], double sens[]) {
    return productOfPartials(comp, f, adjoint, unknowns, nUnknowns, knowns, nKnowns, seed,
                             sens, partial);
}
