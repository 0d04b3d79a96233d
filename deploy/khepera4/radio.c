/* radio.c: see radio.h. */
#define _POSIX_C_SOURCE 200112L
#include "radio.h"

#include <netdb.h>
#include <poll.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/socket.h>
#include <sys/types.h>
#include <unistd.h>

static int resolve(const char *host, int port, struct sockaddr_storage *address, socklen_t *length) {
    char service[16];
    struct addrinfo hints, *found = NULL;
    memset(&hints, 0, sizeof hints);
    hints.ai_family = AF_INET;
    hints.ai_socktype = SOCK_DGRAM;
    snprintf(service, sizeof service, "%d", port);
    if (getaddrinfo(host, service, &hints, &found) != 0 || found == NULL) return -1;
    memcpy(address, found->ai_addr, found->ai_addrlen);
    *length = found->ai_addrlen;
    freeaddrinfo(found);
    return 0;
}

int radio_open(radio_t *r, const char *bind_host, int port, int peers, char *const *addresses) {
    struct sockaddr_storage address;
    socklen_t length;
    int k;
    if (peers > MAX_FOLLOWERS) {
        fprintf(stderr, "radio: at most %d peers\n", MAX_FOLLOWERS);
        return -1;
    }
    r->peers = peers;
    for (k = 0; k < peers; ++k) {
        const char *colon = strrchr(addresses[k], ':');
        size_t host_length = colon ? (size_t)(colon - addresses[k]) : 0;
        if (colon == NULL || host_length == 0 || host_length >= sizeof r->hosts[k] || atoi(colon + 1) <= 0 ||
            atoi(colon + 1) > 65535) {
            fprintf(stderr, "radio: a peer must be HOST:PORT, got '%s'\n", addresses[k]);
            return -1;
        }
        memcpy(r->hosts[k], addresses[k], host_length);
        r->hosts[k][host_length] = '\0';
        r->ports[k] = atoi(colon + 1);
    }
    r->fd = socket(AF_INET, SOCK_DGRAM, 0);
    if (r->fd < 0 || resolve(bind_host, port, &address, &length) != 0 ||
        bind(r->fd, (struct sockaddr *)&address, length) != 0) {
        fprintf(stderr, "radio: cannot listen on %s:%d\n", bind_host, port);
        if (r->fd >= 0) close(r->fd);
        return -1;
    }
    return 0;
}

int radio_send(radio_t *r, const char *line) {
    int k;
    for (k = 0; k < r->peers; ++k) {
        struct sockaddr_storage address;
        socklen_t length;
        if (resolve(r->hosts[k], r->ports[k], &address, &length) != 0) return -1;
        if (sendto(r->fd, line, strlen(line), 0, (struct sockaddr *)&address, length) < 0) return -1;
    }
    return 0;
}

int radio_receive(radio_t *r, char *line, int size, int wait_ms) {
    struct pollfd ready;
    ssize_t n;
    ready.fd = r->fd;
    ready.events = POLLIN;
    if (poll(&ready, 1, wait_ms) <= 0) return 0;
    n = recv(r->fd, line, (size_t)(size - 1), 0);
    if (n < 0) return -1;
    line[n] = '\0';
    return 1;
}

void radio_close(radio_t *r) {
    if (r->fd >= 0) close(r->fd);
}
