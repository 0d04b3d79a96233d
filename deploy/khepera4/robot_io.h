/* robot_io.h: everything the robot program asks of its hardware, in SI units.
 *
 * Two implementations: robot_io_khepera.c (K-Team's libkhepera, built with the cross toolchain) and
 * robot_io_sim.c (a running `khepera-lab bridge` world over TCP on loopback: software in the loop).
 * The program never calls libkhepera directly, so the code tested against the simulator is the code
 * that runs on the robot, down to this interface. */
#ifndef ROBOT_IO_H
#define ROBOT_IO_H

typedef struct robot_io robot_io;

/* Open the robot. `target` is the bridge's HOST:PORT for the simulator (ignored on the robot); `name` is
 * the robot's name in the scenario; `period` is Ts (s), which the bridge checks against its world. NULL on error
 * (with a one-line message on stderr). */
robot_io *robot_io_open(const char *target, const char *name, double period);

/* The start pose the world knows (the simulator): 1 and the pose, or 0 (the robot: give --pose). */
int robot_io_start_pose(robot_io *io, double *x, double *y, double *theta);

/* Block until the next control period begins. 1: a period has begun (its index in *step); 0: the run is
 * over; -1: an error. */
int robot_io_wait_period(robot_io *io, long *step);

/* The eight IR proximity raw readings (0..1023) in firmware order: back-left, left, front-left, front,
 * front-right, right, back-right, back. */
int robot_io_read_ir(robot_io *io, float raw[8]);

/* The wheel encoders' counts (pulses, 147.4 per mm of wheel travel) since the program started. */
int robot_io_read_encoders(robot_io *io, long *left, long *right);

/* Command the wheels (m/s); on the robot, rounded to the firmware's unit of 0.678181 mm/s. */
int robot_io_set_speeds(robot_io *io, double v_left, double v_right);

/* Stop the wheels and release the hardware. */
void robot_io_close(robot_io *io);

#endif
