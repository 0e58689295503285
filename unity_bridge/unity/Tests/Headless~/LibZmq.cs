using System;
using System.Collections.Generic;
using System.Runtime.InteropServices;

namespace Comanip.Headset.Headless
{
    /// <summary>
    /// The few libzmq calls a headset needs, through P/Invoke on Debian's libzmq5. For the package's
    /// tests only: Unity builds use NetMQ (Runtime/Client), which needs no native library.
    /// </summary>
    internal static class LibZmq
    {
        private const string Lib = "libzmq.so.5";

        public const int SUB = 2, DEALER = 5;
        public const int SUBSCRIBE = 6, RCVMORE = 13, LINGER = 17, RECONNECT_IVL = 18, RECONNECT_IVL_MAX = 21,
            MAXMSGSIZE = 22, SNDHWM = 23, RCVHWM = 24, IMMEDIATE = 39, HEARTBEAT_IVL = 75, HEARTBEAT_TTL = 76,
            HEARTBEAT_TIMEOUT = 77;
        public const int DONTWAIT = 1;
        public const short POLLIN = 1;
        public const int EAGAIN = 11, EINTR = 4;

        [StructLayout(LayoutKind.Sequential)]
        public struct PollItem
        {
            public IntPtr Socket;
            public int Fd;
            public short Events;
            public short Revents;
        }

        [DllImport(Lib)] public static extern void zmq_version(out int major, out int minor, out int patch);
        [DllImport(Lib)] public static extern IntPtr zmq_ctx_new();
        [DllImport(Lib)] public static extern int zmq_ctx_term(IntPtr context);
        [DllImport(Lib)] public static extern IntPtr zmq_socket(IntPtr context, int type);
        [DllImport(Lib)] public static extern int zmq_close(IntPtr socket);
        [DllImport(Lib)] public static extern int zmq_connect(IntPtr socket, [MarshalAs(UnmanagedType.LPStr)] string endpoint);
        [DllImport(Lib, EntryPoint = "zmq_setsockopt")] private static extern int SetInt(IntPtr socket, int option, ref int value, UIntPtr size);
        [DllImport(Lib, EntryPoint = "zmq_setsockopt")] private static extern int SetLong(IntPtr socket, int option, ref long value, UIntPtr size);
        [DllImport(Lib, EntryPoint = "zmq_setsockopt")] private static extern int SetBytes(IntPtr socket, int option, byte[] value, UIntPtr size);
        [DllImport(Lib, EntryPoint = "zmq_getsockopt")] private static extern int GetInt(IntPtr socket, int option, ref int value, ref UIntPtr size);
        [DllImport(Lib)] private static extern int zmq_send(IntPtr socket, byte[] buffer, UIntPtr size, int flags);
        [DllImport(Lib)] private static extern int zmq_recv(IntPtr socket, byte[] buffer, UIntPtr size, int flags);
        [DllImport(Lib)] public static extern int zmq_poll([In, Out] PollItem[] items, int count, long timeoutMs);
        [DllImport(Lib)] public static extern int zmq_errno();
        [DllImport(Lib)] private static extern IntPtr zmq_strerror(int errnum);

        public static string Error()
        {
            int e = zmq_errno();
            return Marshal.PtrToStringAnsi(zmq_strerror(e)) + " (errno " + e + ")";
        }

        private static void Check(int rc, string what)
        {
            if (rc != 0)
                throw new InvalidOperationException(what + ": " + Error());
        }

        public static void Set(IntPtr socket, int option, int value)
        {
            Check(SetInt(socket, option, ref value, (UIntPtr)sizeof(int)), "zmq_setsockopt " + option);
        }

        public static void Set(IntPtr socket, int option, long value)
        {
            Check(SetLong(socket, option, ref value, (UIntPtr)sizeof(long)), "zmq_setsockopt " + option);
        }

        public static void Subscribe(IntPtr socket, string topic)
        {
            byte[] t = System.Text.Encoding.UTF8.GetBytes(topic);
            Check(SetBytes(socket, SUBSCRIBE, t, (UIntPtr)t.Length), "subscribe " + topic);
        }

        public static void Connect(IntPtr socket, string endpoint)
        {
            Check(zmq_connect(socket, endpoint), "zmq_connect " + endpoint);
        }

        /// <summary>One frame without waiting; false when the socket would block (no connection, or HWM).</summary>
        public static bool TrySend(IntPtr socket, byte[] frame)
        {
            return zmq_send(socket, frame, (UIntPtr)frame.Length, DONTWAIT) >= 0;
        }

        /// <summary>
        /// One whole multipart message without waiting, or false when none is pending. A frame larger
        /// than the buffer (which is larger than the socket's MAXMSGSIZE) cannot arrive: libzmq drops
        /// the connection first.
        /// </summary>
        public static bool TryReceive(IntPtr socket, byte[] buffer, List<byte[]> frames)
        {
            frames.Clear();
            while (true)
            {
                int n = zmq_recv(socket, buffer, (UIntPtr)buffer.Length, frames.Count == 0 ? DONTWAIT : 0);
                if (n < 0)
                {
                    int e = zmq_errno();
                    if (frames.Count == 0 && (e == EAGAIN || e == EINTR))
                        return false;
                    throw new InvalidOperationException("zmq_recv: " + Error());
                }
                var frame = new byte[Math.Min(n, buffer.Length)];
                Buffer.BlockCopy(buffer, 0, frame, 0, frame.Length);
                frames.Add(frame);
                int more = 0;
                var size = (UIntPtr)sizeof(int);
                Check(GetInt(socket, RCVMORE, ref more, ref size), "zmq_getsockopt RCVMORE");
                if (more == 0)
                    return true;
            }
        }
    }
}
