"""C prototypes of the NI-DAQmx functions the fake library knows, as NIDAQmx.h declares them.

Only real DAQmx names appear here; a name that is not in this table does not exist in the fake library
(``getattr`` raises AttributeError, which nidaqmx's ``DaqFunctionImporter`` turns into
``DaqFunctionNotSupportedError``, exactly as with an old runtime that lacks a function). Each entry is the
fixed part of the parameter list; ``VARARGS`` marks the attribute getters/setters that are C variadic
(``int32 DAQmxGetDeviceAttribute(const char deviceName[], int32 attribute, void *value, ...)``), where
nidaqmx declares only the fixed part in ``argtypes`` and ctypes passes the rest by default conversion.

The tags name C types; :data:`ABI` maps each to the ctypes types that have that C type's size and kind
(what a real CDLL would accept without corrupting the call). ``bool32`` is ``uInt32`` in NIDAQmx.h and
nidaqmx declares several bool32 parameters as ``c_int`` (fillMode, dataLayout): same size, accepted.
"""

from __future__ import annotations

import ctypes

import numpy as np
from nidaqmx._lib import CtypesByteString, c_bool32

VARARGS = "..."

TASK = "TaskHandle"
CSTR = "const char[]"
BUF = "char[]"
I32 = "int32"
U32 = "uInt32"
U64 = "uInt64"
F64 = "float64"
B32 = "bool32"
P_TASK = "TaskHandle*"
P_I32 = "int32*"
P_B32 = "bool32*"
A_F64 = "float64[]"
CA_F64 = "const float64[]"
CA_I32 = "const int32[]"
CA_U8 = "const uInt8[]"

PROTOTYPES: dict[str, tuple[str, ...]] = {
    # system, errors
    "DAQmxSetRuntimeEnvironment": (CSTR, CSTR, CSTR, CSTR),
    "DAQmxGetSystemInfoAttribute": (I32, VARARGS),
    "DAQmxGetErrorString": (I32, BUF, U32),
    "DAQmxGetExtendedErrorInfo": (BUF, U32),
    "DAQmxGetDeviceAttribute": (CSTR, I32, VARARGS),
    "DAQmxResetDevice": (CSTR,),
    # tasks
    "DAQmxCreateTask": (CSTR, P_TASK),
    "DAQmxStartTask": (TASK,),
    "DAQmxStopTask": (TASK,),
    "DAQmxClearTask": (TASK,),
    "DAQmxTaskControl": (TASK, I32),
    "DAQmxGetTaskAttribute": (TASK, I32, VARARGS),
    # channels
    "DAQmxCreateAIVoltageChan": (TASK, CSTR, CSTR, I32, F64, F64, I32, CSTR),
    "DAQmxCreateAOVoltageChan": (TASK, CSTR, CSTR, F64, F64, I32, CSTR),
    "DAQmxCreateDOChan": (TASK, CSTR, CSTR, I32),
    # timing
    "DAQmxCfgSampClkTiming": (TASK, CSTR, F64, I32, I32, U64),
    "DAQmxSetTimingAttribute": (TASK, I32, VARARGS),
    "DAQmxGetTimingAttribute": (TASK, I32, VARARGS),
    # real-time (nidaqmx 1.7 has no wrapper for these)
    "DAQmxSetRealTimeReportMissedSamp": (TASK, B32),
    "DAQmxGetRealTimeReportMissedSamp": (TASK, P_B32),
    "DAQmxSetRealTimeConvLateErrorsToWarnings": (TASK, B32),
    "DAQmxGetRealTimeConvLateErrorsToWarnings": (TASK, P_B32),
    "DAQmxWaitForNextSampleClock": (TASK, F64, P_B32),
    # read / write
    "DAQmxReadAnalogF64": (TASK, I32, F64, B32, A_F64, U32, P_I32, P_B32),
    "DAQmxWriteAnalogF64": (TASK, I32, B32, F64, B32, CA_F64, P_I32, P_B32),
    "DAQmxWriteDigitalLines": (TASK, I32, B32, F64, B32, CA_U8, P_I32, P_B32),
    # watchdog
    "DAQmxCreateWatchdogTimerTaskEx": (CSTR, CSTR, P_TASK, F64),
    "DAQmxCfgWatchdogAOExpirStates": (TASK, CSTR, CA_F64, CA_I32, U32),
    "DAQmxCfgWatchdogDOExpirStates": (TASK, CSTR, CA_I32, U32),
    "DAQmxControlWatchdogTask": (TASK, I32),
    "DAQmxGetWatchdogAttribute": (TASK, CSTR, I32, VARARGS),
}

_INT4 = (ctypes.c_int, ctypes.c_uint, c_bool32)  # 4-byte integers: int32, uInt32, bool32
ABI: dict[str, tuple[type, ...]] = {
    TASK: (ctypes.c_void_p,),
    CSTR: (CtypesByteString, ctypes.c_char_p),
    BUF: (ctypes.c_char_p,),
    I32: _INT4,
    U32: _INT4,
    B32: _INT4,
    U64: (ctypes.c_ulonglong, ctypes.c_uint64),
    F64: (ctypes.c_double,),
}
_POINTEE = {P_TASK: (ctypes.c_void_p,), P_I32: _INT4, P_B32: _INT4}
_ARRAY = {A_F64: (np.float64,), CA_F64: (np.float64,), CA_I32: (np.int32,), CA_U8: (np.uint8, np.bool_)}


def compatible(tag: str, declared: type) -> bool:
    """Whether a ctypes argtype ``declared`` has the C type ``tag``'s size and kind."""
    if tag in ABI:
        return any(declared is t or (isinstance(declared, type) and issubclass(declared, t)) for t in ABI[tag])
    if tag in _POINTEE:
        target = getattr(declared, "_type_", None)
        return isinstance(target, type) and any(target is t or issubclass(target, t) for t in _POINTEE[tag])
    if tag in _ARRAY:
        dtype = getattr(declared, "_dtype_", None)  # numpy.ctypeslib.ndpointer (nidaqmx's wrapped_ndpointer)
        return dtype is not None and any(dtype == np.dtype(d) for d in _ARRAY[tag])
    raise KeyError(tag)
