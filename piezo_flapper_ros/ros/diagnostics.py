"""A node's `diagnostics` message: one DiagnosticStatus, stamped, with its key-values."""

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

from ..schema.timing import ns_to_stamp

OK = DiagnosticStatus.OK
WARN = DiagnosticStatus.WARN
ERROR = DiagnosticStatus.ERROR


def status_array(t_ns, name, level, message, values=(), hardware_id=''):
    """Return a DiagnosticArray stamped t_ns holding one status; values: (key, value)."""
    arr = DiagnosticArray()
    ns_to_stamp(arr.header.stamp, t_ns)
    st = DiagnosticStatus(name=name, hardware_id=hardware_id)
    st.level = level
    st.message = message
    st.values = [KeyValue(key=k, value=str(v)) for k, v in values]
    arr.status = [st]
    return arr
