/* control.h: the lab's control pipeline in C, each part a port of the Python module it names, with the
 * same defaults, so that the program on the robot does what the simulation's controller did:
 * odometry (the world's exact unicycle arc), errors (khepera_lab/sim/formation.py), the authors' additive
 * Braitenberg layer (controllers/braitenberg.py, mode "add"), saturation (model/robot.py), the IR shield
 * (controllers/shield.py, without the obstacle map), the wheel-reversal hysteresis (sim/simulation.py
 * _hold_reversal), the DDPG controller's parking at a still target (controllers/ddpg.py settle_radius)
 * and the leader's wait guard (sim/cooperation.py:
 * slot tolerance, the "cannot move" rule, the radio's drop_timeout; not the optional closing rule). */
#ifndef CONTROL_H
#define CONTROL_H

#define IR_COUNT 8
#define MAX_FOLLOWERS 16

typedef struct {
    double x, y, theta;
} pose_t;

/* The Khepera IV's numbers (khepera_lab/model/data/khepera_iv.toml) and the scenario's settings. */
typedef struct {
    double period;        /* Ts, s */
    double axle;          /* m between the wheels */
    double pulses_per_m;  /* encoder pulses per metre of wheel travel */
    double wheel_limit;   /* m/s, each wheel */
    int avoidance;        /* the Braitenberg layer on */
    double sensing_range; /* m of zero closeness */
    double speed_scale;   /* V the weights multiply, m/s */
    int shield;           /* the IR shield on */
    double min_gap;       /* m the shield keeps */
    double decay;         /* share of a gap's excess one step may close */
    double reversal_hold; /* s a wheel reversal must persist before it is obeyed (0: off) */
} settings_t;

/* The wheel-reversal hysteresis's memory (model/scenario.py SmoothingConfig, sim/simulation.py). */
typedef struct {
    double obeyed[2]; /* the last command let through, m/s */
    int asked;        /* control periods in a row a reversal of it has been asked for */
} reversal_t;

void settings_defaults(settings_t *s);

/* The wrap of an angle to (-pi, pi]. */
double wrap_angle(double angle);

/* Move `pose` by one control period's wheel travel (m), along the exact arc. */
void odometry_step(pose_t *pose, double left, double right, double axle);

/* Distance and heading error from `pose` to (tx, ty). */
void position_errors(const pose_t *pose, double tx, double ty, double *d, double *e);

/* A slot (rho, phi) around a leader pose. */
void slot_position(const pose_t *leader, double rho, double phi, double *x, double *y);

/* The additive Braitenberg layer on (v_left, v_right), from the eight sensed distances (m). */
void avoidance(const settings_t *s, const double distance[IR_COUNT], double *v_left, double *v_right);

/* Each wheel clipped to [-limit, limit]. */
void saturate(double limit, double *v_left, double *v_right);

/* The forward speed bounded so that no seen gap closes below min_gap faster than `decay` per step. */
void shield(const settings_t *s, const double distance[IR_COUNT], double *v_left, double *v_right);

/* The reversal hysteresis (after saturation and the shield): a command that would reverse a wheel,
 * old and new both at least a tenth of the wheel limit, is replaced by the last obeyed command until
 * the reversal has been asked for in every period for longer than reversal_hold. Returns 1 when it
 * replaced the command (the caller shields the held command again), else 0. */
int hold_reversal(const settings_t *s, reversal_t *state, double *v_left, double *v_right);

/* What the wheels get from the controller's (v_left, v_right), in the lab's order (sim/simulation.py
 * Simulation._decide): the Braitenberg layer (if on), saturation, the shield (if on) and saturation, the
 * reversal hysteresis, and a held command shielded and saturated again. */
void command_wheels(const settings_t *s, reversal_t *reversal, const double distance[IR_COUNT], double *v_left,
                    double *v_right);

/* Parking at a target that stands still (controllers/ddpg.py DDPGController._settles): inside `radius`
 * of a target that moved at most STILL_TARGET_SPEED since the last period the robot stops, and stays
 * stopped until the target moves or the robot is beyond `release`. */
#define STILL_TARGET_SPEED 0.002 /* m/s */
typedef struct {
    double radius, release; /* m; radius 0: off */
    int have_last, settled;
    double last_x, last_y, last_t;
} settle_t;

/* Record the target (tx, ty) at time t and the robot's distance d to it; 1 when the robot stops. */
int settle_update(settle_t *s, double tx, double ty, double t, double d);

/* The leader's wait guard over its followers. */
typedef struct {
    int followers;
    double tolerance, timeout, progress, drive, drop_timeout, half_axle;
    int samples;
    double next_sample;
    pose_t poses[MAX_FOLLOWERS][64];
    int pose_count[MAX_FOLLOWERS];
    double driving[MAX_FOLLOWERS][64][2];
    int driving_count[MAX_FOLLOWERS];
    double command_sum[MAX_FOLLOWERS][2];
    int command_count[MAX_FOLLOWERS];
    int left_out[MAX_FOLLOWERS];
    pose_t left_at[MAX_FOLLOWERS];
    double heard[MAX_FOLLOWERS];
} guard_t;

/* timeout <= 0: the "cannot move" rule off; drop_timeout <= 0: silent followers kept. Returns -1 if
 * wait_timeout needs more samples than the guard keeps. */
int guard_init(guard_t *g, int followers, double tolerance, double timeout, double progress, double drive,
               double drop_timeout, double half_axle);

/* Record step time `t`: each follower's reported error, pose and last command; heard[k] says whether its
 * report of this step came in. Prints each follower left out or taken back. */
void guard_update(guard_t *g, double t, const double *d, const pose_t *poses, const double (*commanded)[2],
                  const int *heard);

/* The d_s the leader waits for at time t. */
double guard_d_s(const guard_t *g, double t, const double *d);

#endif
