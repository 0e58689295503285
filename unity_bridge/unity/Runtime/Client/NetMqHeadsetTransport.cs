using System;
using System.Collections.Generic;
using System.Threading;
using Comanip.Headset.Protocol;
using NetMQ;
using NetMQ.Sockets;

namespace Comanip.Headset.Client
{
    /// <summary>Where the experiment server is and how to reach it.</summary>
    public sealed class HeadsetEndpoint
    {
        public string Host = "127.0.0.1";
        public int StreamPort = 5560;
        public int RequestPort = 5561;
        /// <summary>Null for a plain connection (loopback only); see <see cref="CurveKeys.Decide"/>.</summary>
        public CurveKeys Curve;
    }

    /// <summary>
    /// NetMQ sockets for one <see cref="HeadsetLink"/>: a SUB on the server's stream and a DEALER
    /// on its request ROUTER, both owned by one NetMQPoller thread. Everything that touches a
    /// socket or the link's I/O side runs on that thread; the main thread only reads the link's
    /// thread-safe side. Frames are time-stamped the moment the poller hands them over, and the
    /// server's clock pings are answered from here, so clock samples do not wait for a Unity frame.
    /// What happens to each frame is <see cref="LinkPump"/>'s, shared with the libzmq transport the
    /// package's tests run a whole session with (Tests/Headless).
    /// </summary>
    public sealed class NetMqHeadsetTransport : IHeadsetTransport
    {
        private static readonly TimeSpan TickPeriod = TimeSpan.FromMilliseconds(5);
        private static readonly TimeSpan GoodbyeWait = TimeSpan.FromMilliseconds(300);

        private readonly HeadsetLink _link;
        private readonly HeadsetEndpoint _endpoint;
        private readonly NetMQPoller _poller = new NetMQPoller();
        private readonly NetMQTimer _timer = new NetMQTimer(TickPeriod);
        private readonly ManualResetEventSlim _goodbyeDone = new ManualResetEventSlim(false);
        private SubscriberSocket _sub;
        private DealerSocket _dealer;
        private List<byte[]> _frames = new List<byte[]>();
        private volatile bool _goodbyeRequested;
        private readonly GoodbyeSequence _goodbye = new GoodbyeSequence();
        private bool _started;
        private bool _running;
        private bool _disposed;

        /// <summary>Frames the request socket would not take (high-water mark reached); they are dropped, not blocked on.</summary>
        public int SendsDropped { get; private set; }

        private string _lastError;

        /// <summary>The last exception on the poller thread since the previous call (null when none), for the main thread to log.</summary>
        public string TakeError()
        {
            return Interlocked.Exchange(ref _lastError, null);
        }

        private static bool _forcedDotNet;

        /// <summary>
        /// AsyncIO.ForceDotNet.Force(), once per process and before the first socket: NetMQ then uses
        /// managed .NET sockets instead of its IOCP path, which freezes the Windows editor and does
        /// not work on Android/IL2CPP players (zeromq/netmq#422). Harmless where it is not needed.
        /// </summary>
        public static void ForceManagedSockets()
        {
            if (_forcedDotNet)
                return;
            AsyncIO.ForceDotNet.Force();
            _forcedDotNet = true;
        }

        public NetMqHeadsetTransport(HeadsetLink link, HeadsetEndpoint endpoint)
        {
            _link = link;
            _endpoint = endpoint;
        }

        /// <summary>Open the sockets and start the poller thread. Call <see cref="ForceManagedSockets"/> once before (ComanipHeadsetClient does in Awake).</summary>
        public void Start()
        {
            if (_started)
                throw new InvalidOperationException("transport already started");
            _started = true;
            _sub = CreateSubscriber();
            _dealer = CreateDealer();
            _sub.ReceiveReady += OnStreamReady;
            _timer.Elapsed += OnTick;
            _poller.Add(_sub);
            _poller.Add(_dealer);
            _poller.Add(_timer);
            _link.Connect(MonotonicClock.NowNs()); // before the poller runs: still the only thread touching the link
            Flush();
            _poller.RunAsync();
            _running = true;
        }

        private static void Apply(NetMQSocket socket, int receiveHwm, int sendHwm, CurveKeys curve)
        {
            var o = socket.Options;
            o.Linger = TimeSpan.FromMilliseconds(TransportSettings.LingerMs);
            o.ReceiveHighWatermark = receiveHwm;
            o.SendHighWatermark = sendHwm;
            o.MaxMsgSize = TransportSettings.TransportMaxBytes;
            o.HeartbeatInterval = TimeSpan.FromMilliseconds(TransportSettings.HeartbeatIvlMs);
            o.HeartbeatTimeout = TimeSpan.FromMilliseconds(TransportSettings.HeartbeatTimeoutMs);
            o.HeartbeatTtl = TimeSpan.FromMilliseconds(TransportSettings.HeartbeatTtlMs);
            o.ReconnectInterval = TimeSpan.FromMilliseconds(TransportSettings.ReconnectIvlMs);
            o.ReconnectIntervalMax = TimeSpan.FromMilliseconds(TransportSettings.ReconnectIvlMaxMs);
            if (curve != null)
            {
                o.CurveCertificate = new NetMQCertificate(curve.ClientSecret, curve.ClientPublic);
                o.CurveServerKey = curve.ServerPublic;
            }
        }

        private SubscriberSocket CreateSubscriber()
        {
            var sub = new SubscriberSocket();
            Apply(sub, TransportSettings.StreamReceiveHwm, TransportSettings.RequestHwm, _endpoint.Curve);
            // One subscription per type: SUB matches prefixes, and the server's last-value cache
            // replays each subscribed topic's newest message at once.
            foreach (string topic in HeadsetLink.InboundTypes(ProtocolConstants.StreamLink))
                sub.Subscribe(topic);
            sub.Connect(TransportSettings.Url(_endpoint.Host, _endpoint.StreamPort));
            return sub;
        }

        private DealerSocket CreateDealer()
        {
            var dealer = new DealerSocket();
            Apply(dealer, TransportSettings.RequestHwm, TransportSettings.RequestHwm, _endpoint.Curve);
            // ZMQ_IMMEDIATE: while the server is away a send fails at once instead of queueing
            // stale heartbeats that would all arrive on reconnect; the link says hello again anyway.
            dealer.Options.DelayAttachOnConnect = true;
            dealer.ReceiveReady += OnRequestReady;
            dealer.Connect(TransportSettings.Url(_endpoint.Host, _endpoint.RequestPort));
            return dealer;
        }

        private void OnStreamReady(object sender, NetMQSocketEventArgs e)
        {
            try
            {
                while (e.Socket.TryReceiveMultipartBytes(ref _frames))
                    LinkPump.StreamMessage(_link, _frames, MonotonicClock.NowNs());
            }
            catch (Exception exc)
            {
                _lastError = "stream: " + exc;
            }
        }

        private void OnRequestReady(object sender, NetMQSocketEventArgs e)
        {
            try
            {
                while (e.Socket.TryReceiveMultipartBytes(ref _frames))
                {
                    LinkPump.RequestMessage(_link, _frames, MonotonicClock.NowNs());
                    Flush(); // a clock_pong leaves at once, not at the next tick
                }
            }
            catch (Exception exc)
            {
                _lastError = "requests: " + exc;
            }
        }

        private void OnTick(object sender, NetMQTimerEventArgs e)
        {
            try
            {
                long now = MonotonicClock.NowNs();
                if (_goodbyeRequested)
                {
                    if (_goodbye.Step(_link, "application quit"))
                        _goodbyeDone.Set(); // acked, or not connected: nobody to tell
                    Flush();
                    return;
                }
                _link.Tick(now);
                Flush();
            }
            catch (Exception exc)
            {
                _lastError = "tick: " + exc;
            }
        }

        private void Flush()
        {
            SendsDropped += LinkPump.Flush(_link, frame => _dealer.TrySendFrame(TimeSpan.Zero, frame), MonotonicClock.NowNs);
        }

        /// <summary>
        /// Say goodbye (waiting at most 300 ms for the server's ack), stop the poller and dispose
        /// every socket. NetMQConfig.Cleanup() is the owner's call, after all transports are disposed.
        /// </summary>
        public void Dispose()
        {
            if (_disposed)
                return;
            _disposed = true;
            if (_running)
            {
                _goodbyeRequested = true;
                _goodbyeDone.Wait(GoodbyeWait);
                _poller.Stop();
            }
            _poller.Dispose();
            if (_sub != null)
                _sub.Dispose();
            if (_dealer != null)
                _dealer.Dispose();
            _goodbyeDone.Dispose();
        }
    }
}
