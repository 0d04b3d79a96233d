/* robot_io_khepera.c: robot_io.h on a real Khepera IV, through K-Team's libkhepera (build with the cross
 * toolchain: `make robot`; see README.md). Not compiled or run here: this machine has neither the
 * toolchain nor a robot. The calls follow K-Team's examples (kh4_small_ex.c): kh4_init, knet_open of
 * "Khepera4:dsPic" on the I2C bus, kh4_SetMode(kh4RegSpeed), kh4_set_speed in firmware units,
 * kh4_proximity_ir (12 little-endian 16-bit readings, the 8 of the ring first), kh4_get_position. */
#define _POSIX_C_SOURCE 200112L
#include "robot_io.h"

#include <khepera/khepera.h>
#include <stdio.h>
#include <stdlib.h>
#include <time.h>

#define SPEED_UNIT_M_S 0.000678181 /* one firmware speed unit (khepera_iv.toml) */

struct robot_io {
    knet_dev_t *dspic;
    struct timespec next;
    long period_ns;
    long step;
    long left0, right0;
};

robot_io *robot_io_open(const char *target, const char *name, double period) {
    robot_io *io = calloc(1, sizeof *io);
    int left = 0, right = 0;
    (void)target;
    (void)name;
    if (io == NULL) return NULL;
    if (kh4_init(0, NULL) != 0) {
        fprintf(stderr, "robot_io_khepera: cannot initialise libkhepera\n");
        free(io);
        return NULL;
    }
    io->dspic = knet_open("Khepera4:dsPic", KNET_BUS_I2C, 0, NULL);
    if (io->dspic == NULL) {
        fprintf(stderr, "robot_io_khepera: cannot open the dsPic\n");
        free(io);
        return NULL;
    }
    kh4_SetMode(kh4RegSpeed, io->dspic);
    kh4_set_speed(0, 0, io->dspic);
    kh4_get_position(&left, &right, io->dspic);
    io->left0 = left;
    io->right0 = right;
    io->period_ns = (long)(period * 1e9 + 0.5);
    io->step = -1;
    clock_gettime(CLOCK_MONOTONIC, &io->next);
    return io;
}

int robot_io_start_pose(robot_io *io, double *x, double *y, double *theta) {
    (void)io;
    (void)x;
    (void)y;
    (void)theta;
    return 0;
}

int robot_io_wait_period(robot_io *io, long *step) {
    if (io->step >= 0) {
        io->next.tv_nsec += io->period_ns;
        while (io->next.tv_nsec >= 1000000000L) {
            io->next.tv_nsec -= 1000000000L;
            io->next.tv_sec += 1;
        }
        while (clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &io->next, NULL) != 0) {
        }
    }
    *step = ++io->step;
    return 1;
}

int robot_io_read_ir(robot_io *io, float raw[8]) {
    char buffer[256];
    int k;
    if (kh4_proximity_ir(buffer, io->dspic) < 0) return -1;
    for (k = 0; k < 8; ++k)
        raw[k] = (float)((unsigned char)buffer[2 * k] | ((unsigned char)buffer[2 * k + 1] << 8));
    return 0;
}

int robot_io_read_encoders(robot_io *io, long *left, long *right) {
    int l = 0, r = 0;
    if (kh4_get_position(&l, &r, io->dspic) < 0) return -1;
    *left = l - io->left0;
    *right = r - io->right0;
    return 0;
}

int robot_io_set_speeds(robot_io *io, double v_left, double v_right) {
    long left = (long)(v_left / SPEED_UNIT_M_S + (v_left < 0 ? -0.5 : 0.5));
    long right = (long)(v_right / SPEED_UNIT_M_S + (v_right < 0 ? -0.5 : 0.5));
    return kh4_set_speed((int)left, (int)right, io->dspic) < 0 ? -1 : 0;
}

void robot_io_close(robot_io *io) {
    if (io == NULL) return;
    kh4_set_speed(0, 0, io->dspic);
    kh4_SetMode(kh4RegIdle, io->dspic);
    knet_close(io->dspic);
    free(io);
}
