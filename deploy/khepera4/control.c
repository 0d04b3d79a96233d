/* control.c: see control.h; each function names the Python it mirrors. */
#define _POSIX_C_SOURCE 200112L
#include "control.h"

#include <math.h>
#include <stdio.h>

#define TAU 6.283185307179586
#define PI 3.141592653589793

/* Firmware order of the IR ring (controllers/braitenberg.py). */
enum { BACK_LEFT, LEFT, FRONT_LEFT, FRONT, FRONT_RIGHT, RIGHT, BACK_RIGHT, BACK };

static const double ir_angle[IR_COUNT] = {2.356194490192345, 1.5707963267948966, 0.7853981633974483, 0.0,
                                          -0.7853981633974483, -1.5707963267948966, -2.356194490192345,
                                          3.141592653589793};

void settings_defaults(settings_t *s) {
    s->period = 0.05;
    s->axle = 0.1054;
    s->pulses_per_m = 147400.0;
    s->wheel_limit = 0.1;
    s->avoidance = 1;
    s->sensing_range = 0.2;
    s->speed_scale = 0.05;
    s->shield = 1;
    s->min_gap = 0.025;
    s->decay = 0.3;
    s->reversal_hold = 0.0;
}

double wrap_angle(double angle) { /* model/robot.py wrap_angle */
    double wrapped = remainder(angle, TAU);
    return wrapped == -PI ? PI : wrapped;
}

void odometry_step(pose_t *pose, double left, double right, double axle) { /* model/robot.py chord_velocity */
    double travel = 0.5 * (left + right), turn = (right - left) / axle, half = 0.5 * turn;
    double chord = fabs(half) < 1e-9 ? travel : travel * sin(half) / half;
    pose->x += chord * cos(pose->theta + half);
    pose->y += chord * sin(pose->theta + half);
    pose->theta += turn;
}

void position_errors(const pose_t *pose, double tx, double ty, double *d, double *e) { /* sim/formation.py */
    double dx = tx - pose->x, dy = ty - pose->y;
    *d = hypot(dx, dy);
    *e = wrap_angle(atan2(dy, dx) - pose->theta);
}

void slot_position(const pose_t *leader, double rho, double phi, double *x, double *y) {
    double angle = leader->theta + phi;
    *x = leader->x + rho * cos(angle);
    *y = leader->y + rho * sin(angle);
}

static double closeness(const settings_t *s, double distance) {
    if (distance >= s->sensing_range) return 0.0;
    return 1.0 - (distance > 0.0 ? distance : 0.0) / s->sensing_range;
}

void avoidance(const settings_t *s, const double r[IR_COUNT], double *v_left, double *v_right) {
    /* controllers/braitenberg.py BraitenbergLayer.apply, mode "add", the authors' weights (5, 3, 2 ahead;
     * 6 beside, 4 diagonal), min_side_distance 0, no hold, no blend. */
    double limit = s->sensing_range, turn, scale = s->speed_scale;
    int k, seen = 0;
    const int watched[5] = {LEFT, FRONT_LEFT, FRONT, FRONT_RIGHT, RIGHT};
    for (k = 0; k < 5; ++k) seen |= r[watched[k]] < limit;
    if (!seen) return;
    if (closeness(s, r[FRONT]) > 0.0) {
        turn = scale * (5.0 * closeness(s, r[FRONT_LEFT]) + 3.0 * closeness(s, r[FRONT]) +
                        2.0 * closeness(s, r[FRONT_RIGHT]));
    } else {
        double from_left = scale * ((r[LEFT] > 0.0 ? 6.0 * closeness(s, r[LEFT]) : 0.0) +
                                    (r[FRONT_LEFT] > 0.0 ? 4.0 * closeness(s, r[FRONT_LEFT]) : 0.0));
        double from_right = scale * ((r[RIGHT] > 0.0 ? 6.0 * closeness(s, r[RIGHT]) : 0.0) +
                                     (r[FRONT_RIGHT] > 0.0 ? 4.0 * closeness(s, r[FRONT_RIGHT]) : 0.0));
        turn = from_left - from_right;
    }
    *v_left += turn;
    *v_right -= turn;
}

void saturate(double limit, double *v_left, double *v_right) {
    *v_left = *v_left > limit ? limit : (*v_left < -limit ? -limit : *v_left);
    *v_right = *v_right > limit ? limit : (*v_right < -limit ? -limit : *v_right);
}

void shield(const settings_t *s, const double r[IR_COUNT], double *v_left, double *v_right) {
    /* controllers/shield.py shield_wheels, the rays only (a robot has no obstacle map) */
    double lowest = -INFINITY, highest = INFINITY, forward, clamped;
    int k;
    for (k = 0; k < IR_COUNT; ++k) {
        double along = cos(ir_angle[k]), allowed;
        if (fabs(along) < 1e-6) continue;
        allowed = s->decay * (r[k] - s->min_gap) / (s->period * fabs(along));
        if (along > 0) {
            if (allowed < highest) highest = allowed;
        } else if (-allowed > lowest) {
            lowest = -allowed;
        }
    }
    forward = 0.5 * (*v_left + *v_right);
    clamped = lowest > highest ? 0.0 : (forward < lowest ? lowest : (forward > highest ? highest : forward));
    if (clamped == forward) return;
    *v_left += clamped - forward;
    *v_right += clamped - forward;
}

int settle_update(settle_t *s, double tx, double ty, double t, double d) {
    /* controllers/ddpg.py DDPGController._settles */
    double elapsed;
    int still;
    if (s->radius <= 0.0) return 0;
    elapsed = s->have_last ? t - s->last_t : 0.0;
    still = elapsed > 0 && hypot(tx - s->last_x, ty - s->last_y) <= STILL_TARGET_SPEED * elapsed;
    s->last_x = tx, s->last_y = ty, s->last_t = t, s->have_last = 1;
    s->settled = s->settled ? (still && d <= s->release) : (still && d < s->radius);
    return s->settled;
}

int hold_reversal(const settings_t *s, reversal_t *state, double *v_left, double *v_right) {
    /* sim/simulation.py Simulation._hold_reversal, min_speed 0.1 of the limit */
    const double least = 0.1 * s->wheel_limit;
    /* SmoothingConfig.held_steps: halves rounded up, at least one period when the hold is on */
    const long rounded = lround(s->reversal_hold / s->period);
    const long steps = s->reversal_hold > 0 ? (rounded < 1 ? 1 : rounded) : 0;
    double now[2];
    int k, reverses = 0;
    if (steps == 0) return 0;
    now[0] = *v_left, now[1] = *v_right;
    for (k = 0; k < 2; ++k)
        if (now[k] * state->obeyed[k] < 0 && fabs(now[k]) >= least && fabs(state->obeyed[k]) >= least) reverses = 1;
    if (reverses && ++state->asked <= steps) {
        *v_left = state->obeyed[0], *v_right = state->obeyed[1];
        return 1;
    }
    state->asked = 0;
    state->obeyed[0] = now[0], state->obeyed[1] = now[1];
    return 0;
}

void command_wheels(const settings_t *s, reversal_t *reversal, const double distance[IR_COUNT], double *v_left,
                    double *v_right) {
    if (s->avoidance) avoidance(s, distance, v_left, v_right);
    saturate(s->wheel_limit, v_left, v_right);
    if (s->shield) {
        shield(s, distance, v_left, v_right);
        saturate(s->wheel_limit, v_left, v_right);
    }
    if (hold_reversal(s, reversal, v_left, v_right) && s->shield) {
        shield(s, distance, v_left, v_right);
        saturate(s->wheel_limit, v_left, v_right);
    }
}

int guard_init(guard_t *g, int followers, double tolerance, double timeout, double progress, double drive,
               double drop_timeout, double half_axle) {
    int k;
    g->followers = followers;
    g->tolerance = tolerance;
    g->timeout = timeout;
    g->progress = progress;
    g->drive = drive;
    g->drop_timeout = drop_timeout;
    g->half_axle = half_axle;
    g->samples = timeout > 0 ? 1 + (int)lround(timeout / 1.0) : 1;
    if (g->samples > 64 || followers > MAX_FOLLOWERS) return -1;
    g->next_sample = 0.0;
    for (k = 0; k < followers; ++k) {
        g->pose_count[k] = g->driving_count[k] = g->command_count[k] = 0;
        g->command_sum[k][0] = g->command_sum[k][1] = 0.0;
        g->left_out[k] = 0;
        g->heard[k] = 0.0;
    }
    return 0;
}

static double moved(const guard_t *g, const pose_t *a, const pose_t *b) { /* WaitGuard._moved */
    double turn = fabs(remainder(b->theta - a->theta, TAU)) * g->half_axle;
    double shift = hypot(b->x - a->x, b->y - a->y);
    return shift > turn ? shift : turn;
}

/* Append to a window of at most `size` entries (oldest first). */
#define PUSH(array, count, size, value)                                                     \
    do {                                                                                    \
        if ((count) == (size)) {                                                            \
            int i_;                                                                         \
            for (i_ = 1; i_ < (size); ++i_) (array)[i_ - 1] = (array)[i_];                  \
            (array)[(size) - 1] = (value);                                                  \
        } else {                                                                            \
            (array)[(count)++] = (value);                                                   \
        }                                                                                   \
    } while (0)

void guard_update(guard_t *g, double t, const double *d, const pose_t *poses, const double (*commanded)[2],
                  const int *heard) {
    /* WaitGuard.update, without the closing rule */
    int k, i, driving_size = g->samples - 1 > 0 ? g->samples - 1 : 1;
    for (k = 0; k < g->followers; ++k)
        if (heard[k]) g->heard[k] = t;
    if (g->timeout <= 0) return;
    for (k = 0; k < g->followers; ++k) {
        g->command_sum[k][0] += commanded[k][0];
        g->command_sum[k][1] += commanded[k][1];
        g->command_count[k] += 1;
    }
    if (t < g->next_sample - 1e-9) return;
    g->next_sample = t + 1.0;
    for (k = 0; k < g->followers; ++k) {
        pose_t pose = poses[k];
        if (g->pose_count[k] > 0) {
            int count = g->command_count[k] > 0 ? g->command_count[k] : 1;
            double mean[2];
            mean[0] = g->command_sum[k][0] / count;
            mean[1] = g->command_sum[k][1] / count;
            if (g->driving_count[k] == driving_size) {
                for (i = 1; i < driving_size; ++i) {
                    g->driving[k][i - 1][0] = g->driving[k][i][0];
                    g->driving[k][i - 1][1] = g->driving[k][i][1];
                }
                g->driving[k][driving_size - 1][0] = mean[0];
                g->driving[k][driving_size - 1][1] = mean[1];
            } else {
                g->driving[k][g->driving_count[k]][0] = mean[0];
                g->driving[k][g->driving_count[k]][1] = mean[1];
                g->driving_count[k] += 1;
            }
        }
        g->command_sum[k][0] = g->command_sum[k][1] = 0.0;
        g->command_count[k] = 0;
        PUSH(g->poses[k], g->pose_count[k], g->samples, pose);
        if (g->left_out[k]) {
            if (moved(g, &g->left_at[k], &pose) >= g->progress) {
                g->left_out[k] = 0;
                fprintf(stderr, "t = %.2f s: follower %d back in d_s (moving again)\n", t, k);
            }
            continue;
        }
        if (d[k] <= g->tolerance) continue;
        if (g->pose_count[k] == g->samples && g->driving_count[k] == driving_size) {
            double most = 0.0, left = 0.0, right = 0.0, drove;
            for (i = 0; i < g->pose_count[k]; ++i) {
                double m = moved(g, &g->poses[k][i], &pose);
                if (m > most) most = m;
            }
            for (i = 0; i < g->driving_count[k]; ++i) {
                left += g->driving[k][i][0];
                right += g->driving[k][i][1];
            }
            drove = (fabs(left) > fabs(right) ? fabs(left) : fabs(right)) / g->driving_count[k];
            if (most < g->progress && drove >= g->drive) {
                g->left_out[k] = 1;
                g->left_at[k] = pose;
                fprintf(stderr, "t = %.2f s: follower %d left out of d_s (cannot move: %.1f cm in %.0f s)\n", t,
                        k, most * 100, g->timeout);
            }
        }
    }
}

double guard_d_s(const guard_t *g, double t, const double *d) { /* WaitGuard.d_s_seen with Radio.silent */
    double sum = 0.0;
    int k;
    for (k = 0; k < g->followers; ++k) {
        int silent = g->drop_timeout > 0 && t - g->heard[k] > g->drop_timeout + 1e-9;
        if (!g->left_out[k] && !silent && d[k] - g->tolerance > 0.0) sum += d[k] - g->tolerance;
    }
    return sum;
}
