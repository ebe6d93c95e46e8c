/* clamplessd's control socket: the daemon's side of the protocol in clampless/ctl.h (docs/ctl.md).
 *
 * Read-only requests (version, status, frame, cloud, detections, log, io) are always served; those that move
 * the robot or switch outputs (scan, io_set) need d->manual, set with `mode`; every mutating request (mode,
 * io_set, scan, reset) is logged with the peer's pid and uid and journaled. Everything runs on the event loop's
 * thread; the acquisition thread is touched only through d->acq.snap_* (see daemon.h). */
#ifndef CLAMPLESSD_CTL_H
#define CLAMPLESSD_CTL_H

struct daemon;

/* After the loop exists: the socket at daemon.ctl_socket (default /run/clampless/ctl.sock), mode 0660, group
 * daemon.ctl_group; registers its fds and a timer on d->loop. 0 or a negative error (message set). */
int ctl_open(struct daemon *d);
/* Closes every client and removes the socket; a manual scan in flight is abandoned (laser off). */
void ctl_close(struct daemon *d);
/* The cycle's scan was matched: keep its cloud and detections for `cloud` and `detections`. Called on the loop
 * thread before the cycle goes on (a rescan empties d->cloud within the same tick: polling for it later kept an
 * empty cloud). */
void ctl_scan_matched(struct daemon *d);

#endif
