"""
The live progress line of a batch: done / total, failures, rate and time left, on stderr.

On a terminal the line is redrawn in place (carriage return) at most every
``TTY_INTERVAL_S``; into a file or pipe (a cluster job's log) a new line is written every
``LOG_INTERVAL_S``, so logs stay short.
"""
import sys
import time

TTY_INTERVAL_S = 0.2
LOG_INTERVAL_S = 10.0


def _duration(seconds):
    seconds = int(round(seconds))
    hours, rest = divmod(seconds, 3600)
    minutes, secs = divmod(rest, 60)
    return f'{hours}:{minutes:02d}:{secs:02d}' if hours else f'{minutes}:{secs:02d}'


class Progress:
    """
    Progress of a batch of rows.

    Parameters
    ----------
    total : int
        Rows to process in this run.
    stream : file, optional
        Where the line goes (default ``sys.stderr``).
    label : str
        Prefix of the line.
    clock : callable, optional
        Monotonic clock in seconds (tests inject one).

    """

    def __init__(self, total, stream=None, label='fit-batch', clock=time.monotonic):
        self.total = int(total)
        self.stream = stream if stream is not None else sys.stderr
        self.label = label
        self.clock = clock
        self.done = 0
        self.failed = 0
        self.started = clock()
        self._base = 0
        self._last = None
        self._drawn = None
        self._width = 0
        isatty = getattr(self.stream, 'isatty', None)
        self.tty = bool(isatty and isatty())

    def restart_clock(self):
        """Measure the rate from now on (rows counted so far took no engine time)."""
        self.started = self.clock()
        self._base = self.done

    def line(self):
        """Return the text of the progress line, without a line end."""
        elapsed = max(self.clock() - self.started, 1e-9)
        rate = (self.done - self._base) / elapsed
        if self.done >= self.total:
            eta = f'took {_duration(elapsed)}'
        elif rate > 0.0:
            eta = f'ETA {_duration((self.total - self.done) / rate)}'
        else:
            eta = 'ETA -'
        return (f'{self.label}: {self.done}/{self.total} bags done, {self.failed} failed, '
                f'{rate:.2f} bags/s, {eta}')

    def update(self, done=1, failed=0, force=False, draw=True):
        """
        Count rows and redraw the line when due.

        Parameters
        ----------
        done : int
            Rows finished since the last call.
        failed : int
            Of those, rows with a failure.
        force : bool
            Draw now, whatever the interval.
        draw : bool
            False: only count.

        """
        self.done += int(done)
        self.failed += int(failed)
        if not draw:
            return
        now = self.clock()
        interval = TTY_INTERVAL_S if self.tty else LOG_INTERVAL_S
        if not force and self._last is not None and now - self._last < interval \
                and self.done < self.total:
            return
        self._last = now
        self._drawn = self.done
        text = self.line()
        if self.tty:
            pad = ' ' * max(self._width - len(text), 0)
            self.stream.write('\r' + text + pad)
            self._width = len(text)
        else:
            self.stream.write(text + '\n')
        self.stream.flush()

    def finish(self):
        """Draw the last line (unless it is drawn already) and end it."""
        if self._drawn != self.done:
            self.update(0, 0, force=True)
        if self.tty:
            self.stream.write('\n')
            self.stream.flush()
