using System;
using System.Collections.Generic;
using System.Text;

namespace Comanip.Headset.Protocol
{
    /// <summary>
    /// The sockets of one <see cref="HeadsetLink"/>, whatever ZeroMQ library provides them: a SUB on
    /// the server's stream and a DEALER on its request port (docs/protocol.md, "Writing a headset
    /// client"), served from one thread of the transport's own. <c>NetMqHeadsetTransport</c> is the
    /// one Unity uses; the package's tests run the same link through one over libzmq. Every frame
    /// goes through <see cref="LinkPump"/>, so the rules for what a frame is live in one place.
    /// </summary>
    public interface IHeadsetTransport : IDisposable
    {
        /// <summary>Open and connect both sockets (options from <see cref="TransportSettings"/>), say hello, start serving the link.</summary>
        void Start();

        /// <summary>Frames the request socket would not take (no connection yet, or its high-water mark): dropped, never blocked on.</summary>
        int SendsDropped { get; }

        /// <summary>The last exception on the transport's thread since the previous call (null when none), for the app to log.</summary>
        string TakeError();
    }

    /// <summary>
    /// What a transport does with frames, the same for every socket library: check the frame count,
    /// hand each frame to the link stamped with its receipt time, and send what the link has queued
    /// without ever blocking. Called only from the transport's socket thread.
    /// </summary>
    public static class LinkPump
    {
        /// <summary>One multipart message from the SUB: [topic, envelope] or it is rejected as malformed.</summary>
        public static void StreamMessage(HeadsetLink link, IList<byte[]> frames, long receivedNs)
        {
            if (frames.Count != 2)
            {
                link.StreamInbox.Reject(RejectReasons.Malformed, "expected [topic, envelope], got " + frames.Count + " frames");
                return;
            }
            link.OnStreamFrame(Encoding.UTF8.GetString(frames[0]), frames[1], receivedNs);
        }

        /// <summary>One message from the DEALER: a single frame (a reply or a server ping) or it is rejected as malformed.</summary>
        public static void RequestMessage(HeadsetLink link, IList<byte[]> frames, long receivedNs)
        {
            if (frames.Count != 1)
            {
                link.RequestInbox.Reject(RejectReasons.Malformed, "expected one frame, got " + frames.Count);
                return;
            }
            link.OnRequestFrame(frames[0], receivedNs);
        }

        /// <summary>
        /// Send every queued frame with <paramref name="trySend"/> (a zero-timeout send); a frame it
        /// refuses is dropped and the link told, so a hello is tried again soon. Returns the number dropped.
        /// </summary>
        public static int Flush(HeadsetLink link, Func<byte[], bool> trySend, Func<long> clockNs)
        {
            int dropped = 0;
            byte[] frame;
            while (link.TryTakeOutgoing(out frame))
                if (!trySend(frame))
                {
                    dropped++;
                    link.OnSendFailed(clockNs());
                }
            return dropped;
        }
    }

    /// <summary>
    /// Leaving on purpose, as a transport's socket thread runs it tick by tick: say goodbye once,
    /// then wait for its ack (the owner bounds the wait). Shared so every transport leaves the same way.
    /// </summary>
    public sealed class GoodbyeSequence
    {
        private bool _sent;

        /// <summary>One tick while leaving; true once there is nothing left to wait for (acked, or nobody to tell).</summary>
        public bool Step(HeadsetLink link, string reason)
        {
            if (!_sent)
            {
                _sent = true;
                return !link.Goodbye(reason);
            }
            return link.GoodbyeAcked;
        }
    }
}
