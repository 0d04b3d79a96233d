/* radio.h: the paper's §3 radio over UDP. The leader sends its pose every control period ("P k x y theta",
 * k its own period count); each follower answers with its distance to its slot, its pose and its last wheel
 * command, naming the leader's period of the pose it used ("R k index d x y theta v_left v_right"). Each
 * side waits for the other's message until a deadline, and otherwise works from the last one it heard. */
#ifndef RADIO_H
#define RADIO_H

#include "control.h"

typedef struct {
    int fd;
    int peers;
    char hosts[MAX_FOLLOWERS][64];
    int ports[MAX_FOLLOWERS];
} radio_t;

/* Listen on UDP `port` (on `bind_host`) and talk to the peers "HOST:PORT" given. 0, or -1 with a message. */
int radio_open(radio_t *r, const char *bind_host, int port, int peers, char *const *addresses);

/* Send one line to every peer. */
int radio_send(radio_t *r, const char *line);

/* Receive one line, waiting at most `wait_ms`: 1 and the line, 0 on timeout, -1 on error. */
int radio_receive(radio_t *r, char *line, int size, int wait_ms);

void radio_close(radio_t *r);

#endif
