/* main.c: the Khepera IV robot program. Every control period Ts (paper Fig. 3-4):
 *
 *   encoders -> odometry -> radio (leader: its pose out, the followers' reports in; follower: the leader's
 *   pose in, its report out) -> errors e, d (and d_s for a cooperative leader) -> the exported policy (or
 *   0 while parked at a still target) -> the Braitenberg layer -> saturation -> the shield -> the reversal
 *   hysteresis (a held command shielded again) -> the wheels.
 *
 * Hardware goes through robot_io.h: built with robot_io_khepera.c it drives a real robot, with
 * robot_io_sim.c a `khepera-lab bridge` world (software in the loop). Options: see usage() and README.md. */
#define _POSIX_C_SOURCE 200112L
#include <math.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include "control.h"
#include "policy.h"
#include "radio.h"
#include "robot_io.h"

#define LINE 512

/* Set by SIGINT or SIGTERM: the loop ends after the current period and robot_io_close stops the wheels. */
static volatile sig_atomic_t stop_requested = 0;

static void request_stop(int signal_number) {
    (void)signal_number;
    stop_requested = 1;
}

typedef struct {
    int leader, cooperative, followers, index, listen_port, radio_wait_ms;
    long steps;
    const char *name, *bridge, *bind_host, *log;
    char *peers[MAX_FOLLOWERS];
    int peer_count;
    int have_pose;
    pose_t pose;
    double target_x, target_y, rho, phi;
    double tolerance, wait_timeout, wait_progress, wait_drive, drop_timeout;
    settings_t settings;
    settle_t settle;
} options_t;

static void usage(void) {
    fprintf(stderr,
            "usage: khepera4 --role leader|follower --name NAME [--bridge HOST:PORT] [--pose X,Y,THETA]\n"
            "  leader:   --target X,Y [--cooperative] [--peer HOST:PORT]... (one per follower, in order)\n"
            "  follower: --index K --slot RHO,PHI --peer HOST:PORT (the leader)\n"
            "  radio:    --listen PORT [--bind HOST] [--radio-wait-ms MS]\n"
            "  control:  [--period S] [--wheel-limit M_S] [--no-avoidance] [--no-shield] [--slot-tolerance M]\n"
            "            [--wait-timeout S] [--wait-progress M] [--wait-drive M_S] [--drop-timeout S]\n"
            "            [--reversal-hold S] [--settle-radius M] [--settle-release M]\n"
            "  run:      [--steps N] [--log FILE.csv]\n");
}

static int number(const char *text, double low, double high, double *value, const char *field) {
    char *end;
    double v = strtod(text, &end);
    if (end == text || *end != '\0' || !(v >= low && v <= high)) {
        fprintf(stderr, "khepera4: %s must be a number in [%g, %g], got '%.40s'\n", field, low, high, text);
        return -1;
    }
    *value = v;
    return 0;
}

static int numbers(const char *text, int count, double *values, const char *field) {
    char copy[128], *part, *rest;
    int k;
    if (strlen(text) >= sizeof copy) {
        fprintf(stderr, "khepera4: %s is too long\n", field);
        return -1;
    }
    strcpy(copy, text);
    rest = copy;
    for (k = 0; k < count; ++k) {
        part = rest;
        rest = strchr(rest, ',');
        if ((rest == NULL) != (k == count - 1)) {
            fprintf(stderr, "khepera4: %s takes %d numbers separated by commas, got '%.40s'\n", field, count, text);
            return -1;
        }
        if (rest != NULL) *rest++ = '\0';
        if (number(part, -1e6, 1e6, &values[k], field) != 0) return -1;
    }
    return 0;
}

static int parse(int argc, char **argv, options_t *o) {
    int k;
    double v[3];
    memset(o, 0, sizeof *o);
    settings_defaults(&o->settings);
    o->bind_host = "0.0.0.0";
    o->radio_wait_ms = 20;
    o->index = -1;
    o->steps = -1;
    o->wait_timeout = 10.0;
    o->wait_progress = 0.02;
    o->wait_drive = 0.005;
    o->drop_timeout = 2.0;
    o->settle.release = 0.04;
    for (k = 1; k < argc; ++k) {
        const char *key = argv[k], *value = k + 1 < argc ? argv[k + 1] : NULL;
        double x;
        if (strcmp(key, "--cooperative") == 0) { o->cooperative = 1; continue; }
        if (strcmp(key, "--no-avoidance") == 0) { o->settings.avoidance = 0; continue; }
        if (strcmp(key, "--no-shield") == 0) { o->settings.shield = 0; continue; }
        if (value == NULL) {
            fprintf(stderr, "khepera4: %s needs a value\n", key);
            return -1;
        }
        ++k;
        if (strcmp(key, "--role") == 0) {
            if (strcmp(value, "leader") != 0 && strcmp(value, "follower") != 0) {
                fprintf(stderr, "khepera4: --role must be leader or follower, got '%.40s'\n", value);
                return -1;
            }
            o->leader = strcmp(value, "leader") == 0;
        } else if (strcmp(key, "--name") == 0) o->name = value;
        else if (strcmp(key, "--bridge") == 0) o->bridge = value;
        else if (strcmp(key, "--bind") == 0) o->bind_host = value;
        else if (strcmp(key, "--log") == 0) o->log = value;
        else if (strcmp(key, "--peer") == 0) {
            if (o->peer_count == MAX_FOLLOWERS) {
                fprintf(stderr, "khepera4: at most %d --peer\n", MAX_FOLLOWERS);
                return -1;
            }
            o->peers[o->peer_count++] = (char *)value;
        } else if (strcmp(key, "--pose") == 0) {
            if (numbers(value, 3, v, "--pose") != 0) return -1;
            o->pose.x = v[0], o->pose.y = v[1], o->pose.theta = v[2], o->have_pose = 1;
        } else if (strcmp(key, "--target") == 0) {
            if (numbers(value, 2, v, "--target") != 0) return -1;
            o->target_x = v[0], o->target_y = v[1];
        } else if (strcmp(key, "--slot") == 0) {
            if (numbers(value, 2, v, "--slot") != 0) return -1;
            o->rho = v[0], o->phi = v[1];
        } else {
            struct { const char *key; double low, high, *into; } fields[] = {
                {"--period", 0.001, 1.0, &o->settings.period},
                {"--wheel-limit", 0.001, 0.813, &o->settings.wheel_limit},
                {"--slot-tolerance", 0.0, 1.0, &o->tolerance},
                {"--wait-timeout", 0.0, 60.0, &o->wait_timeout},
                {"--wait-progress", 1e-6, 1.0, &o->wait_progress},
                {"--wait-drive", 0.0, 10.0, &o->wait_drive},
                {"--drop-timeout", 0.0, 3600.0, &o->drop_timeout},
                {"--reversal-hold", 0.0, 5.0, &o->settings.reversal_hold},
                {"--settle-radius", 0.0, 1.0, &o->settle.radius},
                {"--settle-release", 0.0, 2.0, &o->settle.release},
            };
            size_t f;
            int found = 0;
            for (f = 0; f < sizeof fields / sizeof fields[0]; ++f) {
                if (strcmp(key, fields[f].key) == 0) {
                    if (number(value, fields[f].low, fields[f].high, fields[f].into, key) != 0) return -1;
                    found = 1;
                }
            }
            if (found) continue;
            if (strcmp(key, "--index") == 0) {
                if (number(value, 0, MAX_FOLLOWERS - 1, &x, key) != 0) return -1;
                o->index = (int)x;
            } else if (strcmp(key, "--listen") == 0) {
                if (number(value, 1, 65535, &x, key) != 0) return -1;
                o->listen_port = (int)x;
            } else if (strcmp(key, "--radio-wait-ms") == 0) {
                if (number(value, 0, 60000, &x, key) != 0) return -1;
                o->radio_wait_ms = (int)x;
            } else if (strcmp(key, "--steps") == 0) {
                if (number(value, 1, 1e9, &x, key) != 0) return -1;
                o->steps = (long)x;
            } else {
                fprintf(stderr, "khepera4: unknown option '%.40s'\n", key);
                usage();
                return -1;
            }
        }
    }
    if (o->name == NULL) {
        fprintf(stderr, "khepera4: --name is required\n");
        usage();
        return -1;
    }
    if (!o->leader && (o->index < 0 || o->peer_count != 1)) {
        fprintf(stderr, "khepera4: a follower needs --index and exactly one --peer (the leader)\n");
        return -1;
    }
    if ((o->peer_count > 0 || !o->leader) && o->listen_port == 0) {
        fprintf(stderr, "khepera4: the radio needs --listen PORT\n");
        return -1;
    }
    if (o->leader && KHEPERA_POLICY_TAKES_D_S && !o->cooperative) {
        fprintf(stderr, "khepera4: this policy takes d_s: run it with --cooperative, or build with a follower policy\n");
        return -1;
    }
    if (o->settle.release < o->settle.radius) {
        fprintf(stderr, "khepera4: --settle-release (%g) must be at least --settle-radius (%g)\n", o->settle.release,
                o->settle.radius);
        return -1;
    }
    o->followers = o->leader ? o->peer_count : 0;
    return 0;
}

static double now_ms(void) {
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return t.tv_sec * 1e3 + t.tv_nsec / 1e6;
}

typedef struct {
    int heard;
    double d;
    pose_t pose;
    double command[2];
} report_t;

/* 1 when every value is finite: a radio message carrying nan or inf is ignored like a garbled one, so
 * another machine on the network cannot stop a robot by sending one. */
static int all_finite(const double *values, int count) {
    int i;
    for (i = 0; i < count; ++i)
        if (!isfinite(values[i])) return 0;
    return 1;
}

/* The leader: its pose out, then the followers' reports of period k until all are in or the deadline. */
static void leader_radio(const options_t *o, radio_t *radio, long k, const pose_t *pose, report_t *reports) {
    char line[LINE];
    int f, waiting = o->cooperative ? o->followers : 0;
    double deadline = now_ms() + o->radio_wait_ms;
    for (f = 0; f < o->followers; ++f) reports[f].heard = 0;
    snprintf(line, sizeof line, "P %ld %.17g %.17g %.17g", k, pose->x, pose->y, pose->theta);
    radio_send(radio, line);
    while (waiting > 0) {
        double left = deadline - now_ms();
        long step;
        int index;
        report_t r;
        if (left <= 0 || radio_receive(radio, line, sizeof line, (int)ceil(left)) != 1) break;
        if (sscanf(line, "R %ld %d %lf %lf %lf %lf %lf %lf", &step, &index, &r.d, &r.pose.x, &r.pose.y,
                   &r.pose.theta, &r.command[0], &r.command[1]) != 8 ||
            !all_finite(&r.d, 1) || !all_finite(&r.pose.x, 1) || !all_finite(&r.pose.y, 1) ||
            !all_finite(&r.pose.theta, 1) || !all_finite(r.command, 2) || step != k || index < 0 || index >= o->followers || reports[index].heard)
            continue;
        r.heard = 1;
        reports[index] = r;
        --waiting;
    }
    while (radio_receive(radio, line, sizeof line, 0) == 1) {
    }
}

/* A follower: the newest leader pose sent after the one it last used, waiting for it until the deadline
 * (or the last one heard). Returns the leader's period number of the pose in use, which the report
 * echoes: the robots' clocks and period counts are their own, so the leader matches a report to its
 * period by that number, never by the follower's. */
static long follower_radio(const options_t *o, radio_t *radio, long used, pose_t *leader) {
    char line[LINE];
    double deadline = now_ms() + o->radio_wait_ms;
    long newest = used;
    int wait = o->radio_wait_ms;
    for (;;) {
        long step;
        pose_t p;
        int got = radio_receive(radio, line, sizeof line, wait);
        if (got != 1) {
            if (newest > used || now_ms() >= deadline) return newest;
            wait = (int)ceil(deadline - now_ms());
            continue;
        }
        if (sscanf(line, "P %ld %lf %lf %lf", &step, &p.x, &p.y, &p.theta) == 4 && step > newest &&
            all_finite(&p.x, 1) && all_finite(&p.y, 1) && all_finite(&p.theta, 1)) {
            *leader = p;
            newest = step;
        }
        /* after the first new pose, only what is already queued: take the newest of it */
        wait = newest > used ? 0 : (int)ceil(deadline - now_ms());
        if (wait < 0) wait = 0;
    }
}

int main(int argc, char **argv) {
    options_t o;
    robot_io *io;
    radio_t radio;
    guard_t *guard = NULL;
    report_t reports[MAX_FOLLOWERS];
    double reported_d[MAX_FOLLOWERS], commands[MAX_FOLLOWERS][2], last_command[2] = {0.0, 0.0};
    reversal_t reversal = {{0.0, 0.0}, 0};
    int heard[MAX_FOLLOWERS];
    pose_t pose, poses[MAX_FOLLOWERS], leader = {0.0, 0.0, 0.0};
    long step, last_left = 0, last_right = 0, leader_step = -1;
    int status = 0, have_radio, f, code = 0;
    FILE *log = NULL;
    if (parse(argc, argv, &o) != 0) return 2;
    {
        struct sigaction action;
        memset(&action, 0, sizeof action);
        action.sa_handler = request_stop; /* no SA_RESTART: a blocking read returns, and the loop ends */
        sigemptyset(&action.sa_mask);
        sigaction(SIGINT, &action, NULL);
        sigaction(SIGTERM, &action, NULL);
    }
    have_radio = o.listen_port > 0;
    if (have_radio && radio_open(&radio, o.bind_host, o.listen_port, o.peer_count, o.peers) != 0) return 2;
    if (o.leader && o.cooperative) {
        guard = malloc(sizeof *guard);
        if (guard == NULL || guard_init(guard, o.followers, o.tolerance, o.wait_timeout, o.wait_progress,
                                        o.wait_drive, o.drop_timeout, o.settings.axle / 2) != 0) {
            fprintf(stderr, "khepera4: --wait-timeout needs more samples than the guard keeps\n");
            return 2;
        }
    }
    io = robot_io_open(o.bridge ? o.bridge : "", o.name, o.settings.period);
    if (io == NULL) return 1;
    pose = o.pose;
    if (!o.have_pose && !robot_io_start_pose(io, &pose.x, &pose.y, &pose.theta)) {
        fprintf(stderr, "khepera4: give the robot's start pose with --pose X,Y,THETA\n");
        robot_io_close(io);
        return 2;
    }
    if (o.log != NULL && (log = fopen(o.log, "w")) != NULL)
        fprintf(log, "step,time,x,y,theta,d,e,d_s,v_left,v_right\n");
    while (!stop_requested && (status = robot_io_wait_period(io, &step)) == 1) {
        double t = step * o.settings.period, d, e, d_s = 0.0, v[2], distance[IR_COUNT], tx, ty;
        float raw[IR_COUNT], obs[KHEPERA_POLICY_INPUTS], wheels[2];
        long left, right;
        int k;
        if (o.steps > 0 && step >= o.steps) break;
        if (robot_io_read_encoders(io, &left, &right) != 0 || robot_io_read_ir(io, raw) != 0) {
            fprintf(stderr, "khepera4: cannot read the sensors at step %ld\n", step);
            code = 1;
            break;
        }
        odometry_step(&pose, (left - last_left) / o.settings.pulses_per_m,
                      (right - last_right) / o.settings.pulses_per_m, o.settings.axle);
        last_left = left, last_right = right;
        for (k = 0; k < IR_COUNT; ++k) distance[k] = khepera_ir_distance(raw[k]);
        if (o.leader) {
            tx = o.target_x, ty = o.target_y;
            if (have_radio) leader_radio(&o, &radio, step, &pose, reports);
            if (guard != NULL) {
                for (f = 0; f < o.followers; ++f) {
                    if (reports[f].heard) {
                        reported_d[f] = reports[f].d;
                        poses[f] = reports[f].pose;
                        commands[f][0] = reports[f].command[0];
                        commands[f][1] = reports[f].command[1];
                    }
                    heard[f] = reports[f].heard;
                }
                guard_update(guard, t, reported_d, poses, (const double(*)[2])commands, heard);
                d_s = guard_d_s(guard, t, reported_d);
            }
        } else {
            char line[LINE];
            leader_step = follower_radio(&o, &radio, leader_step, &leader);
            slot_position(&leader, o.rho, o.phi, &tx, &ty);
            position_errors(&pose, tx, ty, &d, &e);
            snprintf(line, sizeof line, "R %ld %d %.17g %.17g %.17g %.17g %.17g %.17g", leader_step, o.index, d, pose.x,
                     pose.y, pose.theta, last_command[0], last_command[1]);
            radio_send(&radio, line);
        }
        position_errors(&pose, tx, ty, &d, &e);
        if (settle_update(&o.settle, tx, ty, t, d)) {
            wheels[0] = wheels[1] = 0.0f;
        } else {
            khepera_policy_observe((float)e, (float)d, (float)d_s, raw, obs);
            if (khepera_policy_forward(obs, wheels) != 0)
                fprintf(stderr, "khepera4: a non-finite input at step %ld\n", step);
        }
        v[0] = wheels[0], v[1] = wheels[1];
        command_wheels(&o.settings, &reversal, distance, &v[0], &v[1]);
        last_command[0] = v[0], last_command[1] = v[1];
        if (robot_io_set_speeds(io, v[0], v[1]) != 0) {
            fprintf(stderr, "khepera4: cannot set the wheel speeds at step %ld\n", step);
            code = 1;
            break;
        }
        if (log != NULL)
            fprintf(log, "%ld,%.4f,%.9f,%.9f,%.9f,%.9f,%.9f,%.9f,%.9f,%.9f\n", step, t, pose.x, pose.y, pose.theta,
                    d, e, d_s, v[0], v[1]);
    }
    if (status < 0 && !stop_requested) code = 1;
    if (log != NULL) fclose(log);
    robot_io_close(io);
    if (have_radio) radio_close(&radio);
    free(guard);
    return code;
}
