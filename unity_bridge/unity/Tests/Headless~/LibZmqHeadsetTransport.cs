using System;
using System.Collections.Generic;
using System.Threading;
using Comanip.Headset.Protocol;

namespace Comanip.Headset.Headless
{
    /// <summary>
    /// The package's transport interface over libzmq: a SUB and a DEALER with the options of
    /// <see cref="TransportSettings"/>, owned by one thread that polls both (5 ms), hands every frame
    /// to the link through <see cref="LinkPump"/> as NetMqHeadsetTransport does, and ticks the link.
    /// No CURVE: the tests run on loopback only, where the server does not ask for it.
    /// </summary>
    internal sealed class LibZmqHeadsetTransport : IHeadsetTransport
    {
        private const int TickMs = 5;
        private static readonly TimeSpan GoodbyeWait = TimeSpan.FromMilliseconds(300);

        private readonly HeadsetLink _link;
        private readonly string _host;
        private readonly int _streamPort, _requestPort;
        private readonly Func<long> _clockNs;
        private readonly ManualResetEventSlim _goodbyeDone = new ManualResetEventSlim(false);
        private readonly GoodbyeSequence _goodbye = new GoodbyeSequence();
        private readonly byte[] _buffer = new byte[TransportSettings.TransportMaxBytes + 1];
        private readonly List<byte[]> _frames = new List<byte[]>();
        private IntPtr _ctx, _sub, _dealer;
        private Thread _thread;
        private volatile bool _goodbyeRequested, _stop;
        private int _sendsDropped;
        private string _lastError;

        public LibZmqHeadsetTransport(HeadsetLink link, string host, int streamPort, int requestPort, Func<long> clockNs)
        {
            _link = link;
            _host = host;
            _streamPort = streamPort;
            _requestPort = requestPort;
            _clockNs = clockNs;
        }

        public int SendsDropped
        {
            get { return Volatile.Read(ref _sendsDropped); }
        }

        public string TakeError()
        {
            return Interlocked.Exchange(ref _lastError, null);
        }

        public void Start()
        {
            if (_thread != null)
                throw new InvalidOperationException("transport already started");
            _ctx = LibZmq.zmq_ctx_new();
            _sub = Open(LibZmq.SUB, TransportSettings.StreamReceiveHwm);
            foreach (string topic in HeadsetLink.InboundTypes(ProtocolConstants.StreamLink))
                LibZmq.Subscribe(_sub, topic);
            LibZmq.Connect(_sub, TransportSettings.Url(_host, _streamPort));
            _dealer = Open(LibZmq.DEALER, TransportSettings.RequestHwm);
            LibZmq.Set(_dealer, LibZmq.IMMEDIATE, 1);
            LibZmq.Connect(_dealer, TransportSettings.Url(_host, _requestPort));
            _link.Connect(_clockNs()); // before the thread runs: still the only thread touching the link
            Flush();
            _thread = new Thread(Run) { IsBackground = true, Name = "comanip headset sockets" };
            _thread.Start();
        }

        private IntPtr Open(int type, int receiveHwm)
        {
            IntPtr s = LibZmq.zmq_socket(_ctx, type);
            if (s == IntPtr.Zero)
                throw new InvalidOperationException("zmq_socket: " + LibZmq.Error());
            LibZmq.Set(s, LibZmq.LINGER, TransportSettings.LingerMs);
            LibZmq.Set(s, LibZmq.RCVHWM, receiveHwm);
            LibZmq.Set(s, LibZmq.SNDHWM, TransportSettings.RequestHwm);
            LibZmq.Set(s, LibZmq.MAXMSGSIZE, (long)TransportSettings.TransportMaxBytes);
            LibZmq.Set(s, LibZmq.HEARTBEAT_IVL, TransportSettings.HeartbeatIvlMs);
            LibZmq.Set(s, LibZmq.HEARTBEAT_TIMEOUT, TransportSettings.HeartbeatTimeoutMs);
            LibZmq.Set(s, LibZmq.HEARTBEAT_TTL, TransportSettings.HeartbeatTtlMs);
            LibZmq.Set(s, LibZmq.RECONNECT_IVL, TransportSettings.ReconnectIvlMs);
            LibZmq.Set(s, LibZmq.RECONNECT_IVL_MAX, TransportSettings.ReconnectIvlMaxMs);
            return s;
        }

        private void Run()
        {
            var items = new[]
            {
                new LibZmq.PollItem { Socket = _sub, Events = LibZmq.POLLIN },
                new LibZmq.PollItem { Socket = _dealer, Events = LibZmq.POLLIN },
            };
            while (!_stop)
            {
                try
                {
                    LibZmq.zmq_poll(items, items.Length, TickMs);
                    while (LibZmq.TryReceive(_sub, _buffer, _frames))
                        LinkPump.StreamMessage(_link, _frames, _clockNs());
                    while (LibZmq.TryReceive(_dealer, _buffer, _frames))
                    {
                        LinkPump.RequestMessage(_link, _frames, _clockNs());
                        Flush(); // a clock_pong leaves at once
                    }
                    if (_goodbyeRequested)
                    {
                        if (_goodbye.Step(_link, "application quit"))
                            _goodbyeDone.Set();
                    }
                    else
                    {
                        _link.Tick(_clockNs());
                    }
                    Flush();
                }
                catch (Exception exc)
                {
                    _lastError = exc.ToString();
                }
            }
        }

        private void Flush()
        {
            int dropped = LinkPump.Flush(_link, frame => LibZmq.TrySend(_dealer, frame), _clockNs);
            if (dropped > 0)
                Interlocked.Add(ref _sendsDropped, dropped);
        }

        /// <summary>Say goodbye (waiting at most 300 ms for the ack), stop the thread, close the sockets and the context.</summary>
        public void Dispose()
        {
            if (_thread != null)
            {
                _goodbyeRequested = true;
                _goodbyeDone.Wait(GoodbyeWait);
                _stop = true;
                _thread.Join();
                _thread = null;
            }
            if (_sub != IntPtr.Zero)
                LibZmq.zmq_close(_sub);
            if (_dealer != IntPtr.Zero)
                LibZmq.zmq_close(_dealer);
            _sub = _dealer = IntPtr.Zero;
            if (_ctx != IntPtr.Zero)
                LibZmq.zmq_ctx_term(_ctx);
            _ctx = IntPtr.Zero;
            _goodbyeDone.Dispose();
        }
    }
}
