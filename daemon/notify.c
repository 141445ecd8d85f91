/* sd_notify without libsystemd: one datagram per state change to $NOTIFY_SOCKET. */
#include <errno.h>
#include <stddef.h>
#include <stdlib.h>
#include <string.h>
#include <sys/socket.h>
#include <sys/un.h>
#include <unistd.h>

#include "daemon.h"

int tf_notify(const char *state) {
    const char *path = getenv("NOTIFY_SOCKET");
    /* Not started by systemd (or by a test that listens): nothing to tell. */
    if (!path || !path[0])
        return 0;
    struct sockaddr_un sun;
    memset(&sun, 0, sizeof(sun));
    sun.sun_family = AF_UNIX;
    size_t n = strlen(path);
    /* Only absolute paths and abstract names ('@' stands for the leading NUL) are valid;
     * anything else (a relative path, a vsock address) is not ours to interpret. */
    if ((path[0] != '/' && path[0] != '@') || n >= sizeof(sun.sun_path))
        return -EINVAL;
    memcpy(sun.sun_path, path, n);
    if (path[0] == '@')
        sun.sun_path[0] = '\0';
    socklen_t len = (socklen_t)(offsetof(struct sockaddr_un, sun_path) + n);
    int fd = socket(AF_UNIX, SOCK_DGRAM | SOCK_CLOEXEC, 0);
    if (fd < 0)
        return -errno;
    /* A socket per message keeps the code stateless; the messages are rare (the watchdog
     * ping is the most frequent, every few seconds). */
    ssize_t w = sendto(fd, state, strlen(state), MSG_NOSIGNAL, (const struct sockaddr *)&sun,
                       len);
    int r = w < 0 ? -errno : 0;
    close(fd);
    return r;
}

uint64_t tf_notify_watchdog_usec(void) {
    const char *usec = getenv("WATCHDOG_USEC");
    if (!usec || !usec[0])
        return 0;
    /* WATCHDOG_PID names the process the watchdog is meant for; a child that inherited
     * the environment must not ping on its parent's behalf. */
    const char *pid = getenv("WATCHDOG_PID");
    if (pid && pid[0]) {
        char *end;
        errno = 0;
        unsigned long long p = strtoull(pid, &end, 10);
        if (errno || *end || p != (unsigned long long)getpid())
            return 0;
    }
    char *end;
    errno = 0;
    unsigned long long v = strtoull(usec, &end, 10);
    if (errno || *end || v == 0)
        return 0;
    return (uint64_t)v;
}
