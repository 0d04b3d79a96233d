/* robot_io_sim.c: robot_io.h against a `khepera-lab bridge` world, over TCP (the protocol is in
 * khepera_lab/deploy/bridge.py). The world steps when every robot's program has answered, so each call
 * of robot_io_wait_period is one control period of simulated time, however fast this machine is. */
#define _POSIX_C_SOURCE 200112L
#include "robot_io.h"

#include <netdb.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/socket.h>
#include <sys/types.h>
#include <unistd.h>

#define LINE_MAX_BYTES 512

struct robot_io {
    int fd;
    char buffer[LINE_MAX_BYTES * 2];
    size_t used;
    long step;
    long left, right;
    float ir[8];
    double start[3];
};

static int send_line(robot_io *io, const char *line) {
    size_t length = strlen(line), sent = 0;
    while (sent < length) {
        ssize_t n = send(io->fd, line + sent, length - sent, 0);
        if (n <= 0) return -1;
        sent += (size_t)n;
    }
    return 0;
}

/* One line from the bridge, without its line break; -1 when the connection ends or a line is too long. */
static int read_line(robot_io *io, char *line, size_t size) {
    for (;;) {
        char *end = memchr(io->buffer, '\n', io->used);
        if (end != NULL) {
            size_t length = (size_t)(end - io->buffer);
            if (length + 1 > size) return -1;
            memcpy(line, io->buffer, length);
            line[length] = '\0';
            io->used -= length + 1;
            memmove(io->buffer, end + 1, io->used);
            return 0;
        }
        if (io->used >= sizeof io->buffer) return -1;
        {
            ssize_t n = recv(io->fd, io->buffer + io->used, sizeof io->buffer - io->used, 0);
            if (n <= 0) return -1;
            io->used += (size_t)n;
        }
    }
}

robot_io *robot_io_open(const char *target, const char *name, double period) {
    char host[256], line[LINE_MAX_BYTES];
    const char *colon = strrchr(target, ':');
    struct addrinfo hints, *found = NULL, *each;
    robot_io *io;
    double bridge_period;
    if (colon == NULL || (size_t)(colon - target) >= sizeof host) {
        fprintf(stderr, "robot_io_sim: --bridge must be HOST:PORT, got '%s'\n", target);
        return NULL;
    }
    memcpy(host, target, (size_t)(colon - target));
    host[colon - target] = '\0';
    memset(&hints, 0, sizeof hints);
    hints.ai_family = AF_UNSPEC;
    hints.ai_socktype = SOCK_STREAM;
    if (getaddrinfo(host, colon + 1, &hints, &found) != 0) {
        fprintf(stderr, "robot_io_sim: cannot resolve '%s'\n", target);
        return NULL;
    }
    io = calloc(1, sizeof *io);
    if (io == NULL) {
        freeaddrinfo(found);
        return NULL;
    }
    io->fd = -1;
    for (each = found; each != NULL && io->fd < 0; each = each->ai_next) {
        io->fd = socket(each->ai_family, each->ai_socktype, each->ai_protocol);
        if (io->fd >= 0 && connect(io->fd, each->ai_addr, each->ai_addrlen) != 0) {
            close(io->fd);
            io->fd = -1;
        }
    }
    freeaddrinfo(found);
    if (io->fd < 0) {
        fprintf(stderr, "robot_io_sim: cannot connect to the bridge at '%s'\n", target);
        free(io);
        return NULL;
    }
    snprintf(line, sizeof line, "HELLO %s\n", name);
    if (send_line(io, line) != 0 || read_line(io, line, sizeof line) != 0) {
        fprintf(stderr, "robot_io_sim: the bridge at '%s' did not answer\n", target);
        robot_io_close(io);
        return NULL;
    }
    if (sscanf(line, "WELCOME %lf %lf %lf %lf", &bridge_period, &io->start[0], &io->start[1], &io->start[2]) != 4) {
        fprintf(stderr, "robot_io_sim: the bridge refused robot '%s': %.200s\n", name, line);
        robot_io_close(io);
        return NULL;
    }
    if (bridge_period < period - 1e-12 || bridge_period > period + 1e-12) {
        fprintf(stderr, "robot_io_sim: the bridge's world runs at Ts = %g s, this program at %g s\n",
                bridge_period, period);
        robot_io_close(io);
        return NULL;
    }
    io->step = -1;
    return io;
}

int robot_io_start_pose(robot_io *io, double *x, double *y, double *theta) {
    *x = io->start[0];
    *y = io->start[1];
    *theta = io->start[2];
    return 1;
}

int robot_io_wait_period(robot_io *io, long *step) {
    char line[LINE_MAX_BYTES];
    float *r = io->ir;
    if (read_line(io, line, sizeof line) != 0) return -1;
    if (strcmp(line, "END") == 0) return 0;
    if (sscanf(line, "SENSE %ld %ld %ld %f %f %f %f %f %f %f %f", &io->step, &io->left, &io->right, &r[0], &r[1],
               &r[2], &r[3], &r[4], &r[5], &r[6], &r[7]) != 11) {
        fprintf(stderr, "robot_io_sim: unexpected line from the bridge: %.200s\n", line);
        return -1;
    }
    *step = io->step;
    return 1;
}

int robot_io_read_ir(robot_io *io, float raw[8]) {
    memcpy(raw, io->ir, sizeof io->ir);
    return 0;
}

int robot_io_read_encoders(robot_io *io, long *left, long *right) {
    *left = io->left;
    *right = io->right;
    return 0;
}

int robot_io_set_speeds(robot_io *io, double v_left, double v_right) {
    char line[LINE_MAX_BYTES];
    snprintf(line, sizeof line, "WHEELS %ld %.17g %.17g\n", io->step, v_left, v_right);
    return send_line(io, line);
}

void robot_io_close(robot_io *io) {
    if (io == NULL) return;
    if (io->fd >= 0) close(io->fd);
    free(io);
}
