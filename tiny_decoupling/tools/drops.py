"""
Messages a recorder's subscription lost, told from the publishers' sequence numbers.

A subscription whose queue overflows drops messages silently: rclpy reports nothing, and
the DDS "message lost" event stays silent for it (measured with Fast DDS).
"""

from typing import Optional


class SequenceGaps:
    """
    Count the messages missing between those received from one publisher.

    A DDS writer numbers its samples 1, 2, 3, ...; a sample the subscription never delivered
    (its queue overflowed, or the writer dropped it from its own history before it was
    acknowledged) leaves a gap. What was sent before the first sample received is not
    counted: the subscription may not have been matched yet. A number going backwards is a
    new publisher, counted from there on.
    """

    def __init__(self):
        self.first: Optional[int] = None
        self.last: Optional[int] = None
        self.missing = 0
        self.numbered = True

    def add(self, sequence) -> None:
        """Take the publication sequence number of the next message (None or 0: not known)."""
        if not sequence:
            self.numbered = False  # the middleware does not number its samples
            return
        if self.first is None:
            self.first = sequence
        elif sequence > self.last + 1:
            self.missing += sequence - self.last - 1
        self.last = sequence


class TopicStatistics:
    """What the recorder knows of one recorded topic: counts and detectable drops."""

    def __init__(self):
        self.recorded = 0
        self.gaps = SequenceGaps()
        self.several_publishers = False

    @property
    def dropped(self) -> Optional[int]:
        """Messages lost in transport, or None when the sequence numbers cannot tell."""
        if self.several_publishers or not self.gaps.numbered:
            return None
        return self.gaps.missing

    def report(self, topic: str) -> str:
        """Say in one line what was recorded and dropped of ``topic``."""
        dropped = self.dropped
        if dropped is not None:
            lost = f'{dropped} dropped'
        elif self.several_publishers:
            lost = 'drops not known (several publishers)'
        else:
            lost = 'drops not known (no publication sequence numbers)'
        return f'{topic}: {self.recorded} recorded, {lost}'
