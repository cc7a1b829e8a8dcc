"""A pickle payload that creates a marker file when unpickled: what must never be unpickled."""

import pickle


class MarkerPayload:
    """Unpickling this object calls open(marker, 'w'): the file appears if code ran."""

    def __init__(self, marker):
        """Remember the marker file's path."""
        self.marker = str(marker)

    def __reduce__(self):
        """Make unpickling call open(marker, 'w')."""
        return (open, (self.marker, 'w'))


def pickle_payload(marker) -> bytes:
    """Return pickle bytes whose loading creates `marker`."""
    return pickle.dumps(MarkerPayload(marker))
